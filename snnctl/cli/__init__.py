"""The command line: ``snnctl`` (the Hydra app, :mod:`.app`; its help, :mod:`.main`) and the
other console scripts (:mod:`.compare`, :mod:`.emulator`, :mod:`.sim2real`, :mod:`.export`,
:mod:`.migrate`). The only room that touches Hydra."""

from pathlib import Path

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"
"""The Hydra config directory (``snnctl/conf/``, package data)."""
