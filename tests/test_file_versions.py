"""Files from another package version or format give one message naming both versions, never a KeyError."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ddscbf_gp import __version__
from ddscbf_gp.data import FORMAT_VERSION, CollectConfig, Dataset, collect
from ddscbf_gp.errors import DataError, FormatError
from ddscbf_gp.learners import fit_gp, fit_mlp, load_model
from ddscbf_gp.systems import load_system


@pytest.fixture(scope="module")
def ds():
    return collect(load_system("pendulum"), CollectConfig(points=12, draws=100, seed=0))


def _rewrite_npz(src, dst, *, meta_fn=None, drop=()):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k not in drop}
    meta = json.loads(str(arrays["metadata"]))
    if meta_fn:
        meta = meta_fn(meta)
    arrays["metadata"] = np.array(json.dumps(meta))
    np.savez(dst, **arrays)


def test_dataset_from_another_format_names_both_versions(tmp_path, ds):
    ds.save(tmp_path / "d.npz")
    meta = json.loads((tmp_path / "d.npz.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION and meta["ddscbf_gp_version"] == __version__
    _rewrite_npz(
        tmp_path / "d.npz",
        tmp_path / "new.npz",
        meta_fn=lambda m: {**m, "format_version": 7, "ddscbf_gp_version": "9.9.9"},
    )
    with pytest.raises(
        FormatError,
        match=rf"written by ddscbf-gp 9\.9\.9 \(dataset format 7\); this is ddscbf-gp {__version__}",
    ):
        Dataset.load(tmp_path / "new.npz")
    # same format number but a key renamed/removed by another version: still a FormatError, no KeyError
    _rewrite_npz(
        tmp_path / "d.npz", tmp_path / "nokey.npz", meta_fn=lambda m: {k: v for k, v in m.items() if k != "N"}
    )
    with pytest.raises(FormatError, match=r"lacks \['N'\]"):
        Dataset.load(tmp_path / "nokey.npz")
    _rewrite_npz(tmp_path / "d.npz", tmp_path / "noarr.npz", drop=("sumsq",))
    with pytest.raises(FormatError, match=r"lacks \['sumsq'\]"):
        Dataset.load(tmp_path / "noarr.npz")


def test_foreign_npz_is_not_a_dataset(tmp_path):
    np.savez(tmp_path / "t.npz", x=np.zeros((3, 2)), x_next=np.zeros((3, 2)))
    with pytest.raises(DataError, match=r"not a ddscbf-gp dataset \(no 'metadata'"):
        Dataset.load(tmp_path / "t.npz")


@pytest.mark.parametrize("learner", ["gp", "mlp"])
def test_model_from_another_version_names_both_versions(tmp_path, ds, learner):
    y, se = ds.estimate()
    m = fit_gp(ds.points, y, se, restarts=1) if learner == "gp" else fit_mlp(ds.points, y, epochs=2)
    m.save(tmp_path / "m.pt")
    d = torch.load(tmp_path / "m.pt", weights_only=True)
    assert d["ddscbf_gp_version"] == __version__
    torch.save({**d, "version": 5, "ddscbf_gp_version": "9.9.9"}, tmp_path / "old.pt")
    with pytest.raises(
        FormatError,
        match=rf"written by ddscbf-gp 9\.9\.9 \(model file version 5\); this is ddscbf-gp {__version__}",
    ):
        load_model(tmp_path / "old.pt", data_hash=None)
    gone = "kernel_name" if learner == "gp" else "hidden"
    torch.save({k: v for k, v in d.items() if k != gone}, tmp_path / "nokey.pt")
    with pytest.raises(FormatError, match=rf"lacking \['{gone}'\]"):
        load_model(tmp_path / "nokey.pt", data_hash=None)


def test_experiment_with_unknown_key_mentions_the_version(tmp_path):
    from ddscbf_gp.errors import ConfigError
    from ddscbf_gp.experiments import load_experiment

    (tmp_path / "e.toml").write_text('name = "x"\nsystem = "pendulum"\n[gp]\nkernal = "rbf"\n')
    with pytest.raises(
        ConfigError,
        match=rf"unknown key 'kernal' \(did you mean 'kernel'\?\).*this is ddscbf-gp {__version__}",
    ):
        load_experiment(str(tmp_path / "e.toml"))
