"""``python -m ddscbf_gp.cli``: the ``ddscbf-gp`` command."""

from . import app

app()
