"""The code's rooms: each module imports only from its own room or below, and Click and tqdm stay in cli/.

A newcomer should find each concern in one obvious place and a frame should
travel one way; these checks keep it so. Ranks, low to high (README,
"Code layout"): a module may import from a rank at or below its own, never
above. A new top-level module or package needs a room here.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "stabcli"

#: room -> rank. Within a rank, rooms may use each other (io and pipeline never do, but view uses diagnostics).
RANKS = {
    # Plain data and rules: no pictures, no files.
    "errors": 0, "geometry": 0, "trace": 0, "latency": 0, "signals": 0, "memory": 0, "picture": 0, "config": 0,
    "result": 0,
    # The stages, each on its own.
    "motion": 1, "smoothing": 1, "render": 1, "metrics": 1, "synth": 1,
    # What every stabilizer shares, and the rules of the modes.
    "frames": 2, "modes": 2, "settings": 2,
    # The one-pass stabilizer; reading and writing video; pass 1's data as a file.
    "pipeline": 3, "io": 3, "motionfile": 3,
    # Two passes.
    "offline": 4,
    # The frame loop, and what observes it.
    "stream": 5, "diagnostics": 5, "view": 5, "score": 5,
    # One input to one output.
    "job": 6,
    # Many.
    "batch": 7,
    # The commands.
    "cli": 8, "entry": 8, "__main__": 8,
}

#: Imports that go up on purpose, each with its reason.
ALLOWED_UP = {
    # The registry of smoother names is the rule for SmoothingConfig(method=...): refused when built.
    ("config", "smoothing"),
}

#: Only the commands draw progress bars and parse options; ``entry`` catches Click's exceptions.
CLI_ONLY = {"click": {"cli", "entry"}, "tqdm": {"cli"}}


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        parts = list(rel.with_suffix("").parts)
        yield path, parts


def _imports(path: pathlib.Path, parts: list[str]):
    """(top-level stabcli room or None, external top-level name or None) of every import in the file."""
    tree = ast.parse(path.read_text())
    package = parts[:-1]  # the package a relative import starts from (for __init__ too)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)] if node.level > 1 else package
                target = base + (node.module.split(".") if node.module else [])
                if not target:  # "from .. import x": a room by name
                    for alias in node.names:
                        yield alias.name, None
                else:
                    yield target[0], None
            elif node.module and node.module.split(".")[0] == "stabcli":
                rest = node.module.split(".")[1:]
                if rest:
                    yield rest[0], None
                else:
                    for alias in node.names:
                        yield (alias.name if alias.name in RANKS else None), None
            elif node.module:
                yield None, node.module.split(".")[0]
        elif isinstance(node, ast.Import):
            for alias in node.names:
                top = alias.name.split(".")
                if top[0] == "stabcli":
                    yield (top[1] if len(top) > 1 else None), None
                else:
                    yield None, top[0]


def test_every_module_has_a_room():
    rooms = {parts[0] for _, parts in _modules() if parts[0] != "__init__"}
    assert sorted(rooms - set(RANKS)) == [], "give the new module a room (rank) in tests/test_layout.py"


@pytest.mark.parametrize("path,parts", list(_modules()), ids=lambda v: "/".join(v) if isinstance(v, list) else "")
def test_imports_go_down_never_up_and_click_tqdm_stay_in_the_commands(path, parts):
    room = parts[0]
    if room == "__init__":
        return  # the package's lazy names
    up, external = [], []
    for target, ext in _imports(path, parts):
        if target is not None and target in RANKS and target != room:
            if RANKS[target] > RANKS[room] and (room, target) not in ALLOWED_UP:
                up.append(target)
        if ext in CLI_ONLY and room not in CLI_ONLY[ext]:
            external.append(ext)
    assert up == [], f"stabcli/{'/'.join(parts)}.py (room {room}, rank {RANKS[room]}) imports from above: {up}"
    assert external == [], f"stabcli/{'/'.join(parts)}.py uses {external}: only the commands (cli/) may"
