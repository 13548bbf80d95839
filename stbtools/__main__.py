"""``python -m stbtools``: the same as the ``stbtools`` command."""

from stbtools.cli.main import app

app(prog_name="stbtools")
