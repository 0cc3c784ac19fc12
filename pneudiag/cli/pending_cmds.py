"""Commands of CONTRACT.md §4 that are not built yet. They say so and exit 2; they never pretend."""

from __future__ import annotations

import typer

from ..errors import NotBuiltError
from .app import app, guarded

_PENDING = {
    "watch": "diagnose a live stream: pneudiag watch [SOURCE] [--rig] [--format text|jsonl]",
}


def _register(name: str, summary: str) -> None:
    @guarded
    def command(ctx: typer.Context) -> int:
        raise NotBuiltError(f"'pneudiag {name}' is not built yet in this version ({summary}).")

    app.command(name, help=f"(not built yet) {summary[0].upper()}{summary[1:]}.",
                context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(command)


for _name, _summary in _PENDING.items():
    _register(_name, _summary)
