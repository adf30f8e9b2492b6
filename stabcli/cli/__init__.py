"""The command line: ``stabilize`` (:mod:`.stabilize`) and ``stabcli`` (:mod:`.tools`).

Click and tqdm are used here only; everything below is the library, which
reports through return values, callbacks and exceptions.
"""

from .stabilize import main

__all__ = ["main"]
