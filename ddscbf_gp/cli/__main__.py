"""``python -m ddscbf_gp.cli``: the ``ddscbf-gp`` command."""

from ddscbf_gp.cli import app

app()
