"""The documentation site: ``mkdocs build --strict`` passes (and fails on a broken link, cross-reference or
snippet — its negative controls), the generated pages cover the code they are generated from, the README fits
on a screen, and the built site renders in headless Chromium (screenshots in ``docs/_shots/``, git-ignored)."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = Path("/usr/bin/chromium")
SHOTS = ROOT / "docs" / "_shots"
README_MAX_LINES = 150
REQUIRED_PAGES = (
    "index.md",
    "getting-started.md",
    "tutorials/your-system.md",
    "tutorials/shield-loop.md",
    "tutorials/logs-to-sigma.md",
    "tutorials/several-barriers.md",
    "tutorials/dask-sweeps.md",
    "tutorials/verifying.md",
    "concepts/estimators.md",
    "concepts/margins.md",
    "concepts/oracle-rule.md",
    "concepts/reproducibility.md",
    "reference/api.md",
    "reference/cli.md",
    "reference/schema.md",
    "decisions.md",
)

_MISSING = [
    m
    for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers")
    if importlib.util.find_spec(m) is None
]
needs_mkdocs = pytest.mark.skipif(
    bool(_MISSING),
    reason=f"the docs extra is not installed ({', '.join(_MISSING)} missing): pip install -e '.[docs]'",
)


def _mkdocs(config: Path, site: Path, *, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        "NO_MKDOCS_2_WARNING": "1",
    }
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--clean", "-f", str(config), "-d", str(site)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The real site, built once with ``--strict`` into a temporary folder."""
    if _MISSING:
        pytest.skip(
            f"the docs extra is not installed ({', '.join(_MISSING)} missing): pip install -e '.[docs]'"
        )
    out = tmp_path_factory.mktemp("site")
    res = _mkdocs(ROOT / "mkdocs.yml", out)
    assert res.returncode == 0, f"mkdocs build --strict failed:\n{res.stdout[-3000:]}\n{res.stderr[-6000:]}"
    return out


def _nav_pages(nav) -> list[str]:
    out = []
    for item in nav:
        for val in item.values() if isinstance(item, dict) else [item]:
            out += _nav_pages(val) if isinstance(val, list) else [val]
    return out


@needs_mkdocs
def test_strict_build_has_every_page_of_the_nav(site):
    import yaml

    nav = _nav_pages(yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"])
    assert set(REQUIRED_PAGES) <= set(nav), set(REQUIRED_PAGES) - set(nav)
    for page in nav:
        html = site / page.replace(".md", ".html")
        assert html.is_file(), f"{page} was not built"
    for md in (ROOT / "docs").rglob("*.md"):  # no page outside the nav (an orphan cannot be found)
        if "_shots" not in md.parts:
            assert md.relative_to(ROOT / "docs").as_posix() in nav, f"{md} is not in mkdocs.yml's nav"


PLANTED = {
    "a link to a missing page": "See [the missing page](no-such-page.md).",
    "a broken cross-reference": "See [learn][ddscbf_gp.no_such_function].",
    "a snippet of a missing file": '```python\n--8<-- "examples/no_such_script.py"\n```',
    "a link to a missing anchor": "See [margins](margins.md#no-such-section).",
}
CLEAN = "See [margins](margins.md#uniform) and [learn][ddscbf_gp.learn].\n\n::: ddscbf_gp.learn"


@needs_mkdocs
def test_strict_build_fails_on_planted_defects(tmp_path):
    """Negative controls: the project's own mkdocs settings on a two-page site, once per planted defect, and
    the same site without a defect (the positive control: the failures are the defects')."""
    import yaml

    cfg = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "margins.md").write_text("# Margins\n\n## Uniform\n\ntext\n")
    cfg.update(docs_dir=str(docs), nav=[{"Home": "index.md"}, {"Margins": "margins.md"}])
    cfg["hooks"] = [str(ROOT / h) for h in cfg["hooks"]]
    for plugin in cfg["plugins"]:
        if isinstance(plugin, dict) and "mkdocstrings" in plugin:
            plugin["mkdocstrings"]["handlers"]["python"]["paths"] = [str(ROOT)]
    (tmp_path / "mkdocs.yml").write_text(yaml.safe_dump(cfg, allow_unicode=True))
    held = []
    for defect, text in PLANTED.items():
        (docs / "index.md").write_text(f"# Home\n\n{text}\n")
        if _mkdocs(tmp_path / "mkdocs.yml", tmp_path / "site").returncode == 0:
            held.append(defect)
    assert not held, f"the strict build passed with {held}"
    (docs / "index.md").write_text(f"# Home\n\n{CLEAN}\n")
    ok = _mkdocs(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert ok.returncode == 0, ok.stderr[-3000:]


@needs_mkdocs
def test_generated_references_cover_the_code(site):
    import typer.main

    import ddscbf_gp
    from ddscbf_gp.cli import app
    from ddscbf_gp.experiments import schema
    from ddscbf_gp.sweeps import Sweep

    api = (site / "reference" / "api.html").read_text()
    for name in ddscbf_gp.__all__:
        if not name.startswith("__"):
            assert f'id="ddscbf_gp.{name}"' in api, f"{name} is exported but not in the API reference"
    cli = (site / "reference" / "cli.html").read_text()
    for name, cmd in typer.main.get_command(app).commands.items():
        assert f"ddscbf-gp {name} [OPTIONS]" in cli, f"`{name}` has no help in the CLI reference"
        for p in cmd.params:
            for opt in getattr(p, "opts", []):
                if opt.startswith("--"):
                    assert opt in cli, f"{name} {opt} is missing from the CLI reference"
    page = (site / "reference" / "schema.html").read_text()
    for cls in (schema.Experiment, *schema._SECTIONS.values(), Sweep):
        for f in dataclasses.fields(cls):
            want = f"<code>[{f.name}]</code>" if f.name in schema._SECTIONS else f"<code>{f.name}</code>"
            assert want in page, f"{cls.__name__}.{f.name} is missing from the schema page"
    for html in site.rglob("*.html"):  # Sphinx roles never reach the reader
        assert ":func:" not in html.read_text() and ":class:" not in html.read_text(), html


def test_schema_generator_reads_fields_and_their_comments():
    """The generator sees a field it has never seen, with its type, default and the comment beside it."""
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import hooks
    finally:
        sys.path.pop(0)

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Planted:
        # a block comment above the field
        gain: float = 0.25  # and one beside it
        mode: str = "fast"

    rows = "\n".join(hooks._table(Planted))
    assert "| `gain` | `float` | `0.25` | a block comment above the field and one beside it |" in rows
    assert '| `mode` | `str` | `"fast"` |  |' in rows
    assert hooks.strip_roles("see :func:<code>learn</code> and :class:<code>~a.B</code>") == (
        "see <code>learn</code> and <code>a.B</code>"
    )


def test_readme_fits_on_a_screen_and_links_into_the_site():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= README_MAX_LINES
    links = [ln.split("](", 1)[1].split(")", 1)[0] for ln in text.split("[")[1:] if "](" in ln]
    local = [link.split("#")[0] for link in links if not link.startswith("http")]
    assert len(local) >= 10
    for link in local:
        assert (ROOT / link).is_file(), f"README links to {link}, which does not exist"
    for word in ("pp [", "seeds 0", "earlier build"):  # measurement history lives in docs/decisions.md
        assert word not in text, word


# -- the rendered site in a real browser ---------------------------------------------------------------


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    return struct.unpack(">II", data[16:24])


def _ink(path: Path) -> float:
    """Fraction of pixels that differ visibly from the page background (the most common colour)."""
    import matplotlib.image as mpimg
    import numpy as np

    img = mpimg.imread(path)[..., :3]
    flat = (img.reshape(-1, 3) * 255).round().astype(np.int16)
    colours, counts = np.unique(flat, axis=0, return_counts=True)
    bg = colours[counts.argmax()]
    return float((np.abs(flat - bg).max(-1) > 40).mean())


def _screenshot(url: str, png: Path, profile: Path) -> None:
    cmd = [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        f"--screenshot={png}",
        "--window-size=1280,900",
        url,
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert png.is_file(), f"chromium wrote no screenshot (exit {res.returncode}):\n{res.stderr[-2000:]}"


@pytest.mark.skipif(not CHROMIUM.is_file(), reason=f"{CHROMIUM} not present: no browser to render the site")
@needs_mkdocs
def test_site_renders_in_headless_chromium(site, tmp_path):
    SHOTS.mkdir(parents=True, exist_ok=True)
    blank = tmp_path / "blank.html"
    blank.write_text("<html><body></body></html>")
    _screenshot(blank.as_uri(), tmp_path / "blank.png", tmp_path / "profile0")
    assert _ink(tmp_path / "blank.png") < 0.002  # the negative control: an empty page has no ink
    for page, name in (("index.html", "landing.png"), ("reference/api.html", "api.png")):
        shot = tmp_path / name
        _screenshot((site / page).as_uri(), shot, tmp_path / f"profile-{name}")
        assert _png_size(shot.read_bytes()) == (1280, 900)
        ink = _ink(shot)
        assert ink > 0.02, f"{page} rendered (almost) blank: {ink:.4f} of the pixels carry ink"
        shutil.copyfile(shot, SHOTS / name)  # for a person to look at (git-ignored)
