"""The install's optional parts (pyproject.toml's extras) and the commands that need them.

The roles and `hil run`'s figures of merit need only the core dependencies. PNG figures need
`plots`, live views `views`, campaigns `campaign` (and their table as Parquet `parquet`): a command that needs a missing one says so in
one line, with the command that installs it, instead of an ImportError's traceback.
"""
from __future__ import annotations

import importlib.util

from hil.errors import MissingExtra

# extra -> the modules it brings that the bench imports
EXTRAS = {
    "plots": ("matplotlib",),
    "views": ("rerun", "foxglove", "websockets"),
    "campaign": ("dask", "distributed"),
    "parquet": ("pyarrow",),
}


def missing(extra: str) -> list[str]:
    """The modules of `extra` that cannot be imported here."""
    return [m for m in EXTRAS[extra] if importlib.util.find_spec(m) is None]


def has(extra: str) -> bool:
    return not missing(extra)


def require(extra: str, what: str) -> None:
    """MissingExtra unless every module of `extra` is installed; `what` names the command or figure."""
    gone = missing(extra)
    if gone:
        raise MissingExtra(f"{what} needs the {extra!r} extra ({gone[0]} is not installed): "
                           f"pip install -e '.[{extra}]' (make test installs every extra)")
