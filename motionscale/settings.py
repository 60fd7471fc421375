"""Settings dataclasses whose fields carry their own help and section.

One frozen dataclass per stage (``TrainConfig``, the evaluation, synth, prepare and closed-loop
settings) defines its defaults, the names its checks refuse values by, and, through
:func:`motionscale.cliargs.add_settings_arguments`, its command-line flags. A leaf: it imports
nothing of motionscale.
"""

from __future__ import annotations

import dataclasses
from typing import Any


def setting(default: Any, help: str, section: str = "", *, choices: tuple | None = None, flag: bool = True) -> Any:
    """A settings field with its help text, its section (a flag group of ``--help``), the values
    it may take (``choices``), and whether the command line sets it (``flag``)."""
    return dataclasses.field(default=default, metadata={"help": help, "section": section, "choices": choices,
                                                        "flag": flag})


def help_of(f: dataclasses.Field) -> str:
    """A settings field's help text, ready for argparse (which formats help with %)."""
    return f.metadata["help"].replace("%", "%%")


def overrides(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """The entries of ``values`` that name a field of the settings class ``cls`` and are not None
    (the flags a user gave; :func:`motionscale.cliargs.add_settings_arguments` defaults them to None)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {name: value for name, value in values.items() if name in names and value is not None}
