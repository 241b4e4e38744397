"""Run many ``ddscbf-gp`` invocations as real processes without paying the import for each one.

``python tests/cli/_cli_fork.py CASES.json OUTDIR`` imports the CLI and what its commands import once, then for
each case ``{"id", "argv", "cwd"}`` forks a child (two at a time: CI has 2 cores) that runs exactly what the
``ddscbf-gp`` console script runs (``ddscbf_gp.cli:app()`` with ``sys.argv``), with its stdout and stderr on one
file of ``OUTDIR``, its exit status as Python's own (``SystemExit`` codes, 1 and a traceback for an uncaught
exception) after the ``atexit`` handlers. Prints ``{id: {"rc", "out"}}`` as JSON. What the one-off import prints
(warnings at import time) is not in a case's output here: the Ctrl-C cases of the sweep stay plain subprocesses
and see it.
"""

from __future__ import annotations

import atexit
import json
import os
import sys
import traceback
from pathlib import Path


def _child(argv: list[str], cwd: str, out: Path) -> None:
    code = 1
    try:
        fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.chdir(cwd)
        sys.argv = ["ddscbf-gp", *argv]
        from ddscbf_gp.cli import app

        try:
            app()
            code = 0
        except SystemExit as exc:  # what the interpreter does with it
            if exc.code is None:
                code = 0
            elif isinstance(exc.code, int):
                code = exc.code
            else:
                print(exc.code, file=sys.stderr)
                code = 1
        except BaseException:
            traceback.print_exc()
            code = 1
        atexit._run_exitfuncs()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def main() -> None:
    cases = json.loads(Path(sys.argv[1]).read_text())
    outdir = Path(sys.argv[2])
    import ddscbf_gp.cli  # noqa: F401  (the imports every child shares)
    import ddscbf_gp.experiments  # noqa: F401
    import ddscbf_gp.learners  # noqa: F401
    import verification  # noqa: F401

    sys.stdout.flush()
    sys.stderr.flush()
    running: dict[int, str] = {}
    results: dict[str, dict] = {}
    todo = list(cases)

    def reap() -> None:
        pid, status = os.wait()
        cid = running.pop(pid)
        out = (outdir / f"{cid}.out").read_text(errors="replace")
        results[cid] = {"rc": os.waitstatus_to_exitcode(status), "out": out}

    while todo or running:
        while todo and len(running) < 2:
            case = todo.pop(0)
            pid = os.fork()
            if pid == 0:
                _child(case["argv"], case["cwd"], outdir / f"{case['id']}.out")
            running[pid] = case["id"]
        reap()
    print(json.dumps(results))


if __name__ == "__main__":
    main()
