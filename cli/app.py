"""The ``freqcache`` Typer app. Commands are added as the project grows; see README.md."""

from __future__ import annotations

import typer

app = typer.Typer(help="FreqCache for Qwen2.5-VL navigation models.", no_args_is_help=True)


@app.command()
def version() -> None:
    """Print the installed freqcache-hf version."""
    from freqcache_hf import __version__

    typer.echo(__version__)


def main() -> None:
    """Console-script entry point."""
    app()
