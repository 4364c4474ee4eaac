"""The ``snnctl`` console script: its ``--help`` at once (no Hydra, no library loaded), every
other call to the Hydra app (:mod:`snnctl.cli.app`)."""

from __future__ import annotations

import sys
import textwrap

from snnctl.cli import CONF_DIR

WIDTH = 92
"""Width of the help's wrapped lines, characters."""
HELP_FLAGS = ("-h", "--help")
"""The arguments that print :func:`help_text` (Hydra's own: ``--hydra-help``)."""
GROUPS = (
    ("mode", "what runs"),
    ("plant", "the plant and its physics"),
    ("task", "what the networks see, do and are rewarded for"),
    ("controller", "who controls it"),
    ("rule", "the BDM-SNN's learning rule"),
    ("experiment", "whole experiments, with +experiment=NAME"),
)
"""The config groups the help lists, with what each chooses."""
OTHER_SCRIPTS = (
    ("snnctl-compare", "a report (tables, CIs, figures) over run folders and sweeps"),
    ("snnctl-emulator", "a simulated plate on a pseudo-terminal, for mode=serial"),
    ("snnctl-sim2real", "carry a trained BDM-SNN to a plate: calibrate, then control"),
    ("snnctl-calibrate", "calibrate a real plate: touch screen, servos, delay and lag"),
    ("snnctl-export", "a trained BDM-SNN as a NIR graph"),
    ("snnctl-migrate-checkpoint", "convert a checkpoint of snnctl's first format"),
)
"""The other console scripts (each has its own --help)."""


def options(group: str) -> list[str]:
    """The options of config group ``group`` (its YAML files)."""
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def help_text() -> str:
    """``snnctl --help``."""
    lines = [
        "snnctl: spiking basal-ganglia networks (BDM-SNN) that learn to control a plant online",
        "by reward-modulated STDP, compared with PPO and classical controllers.",
        "",
        "usage: snnctl [KEY=VALUE | GROUP=OPTION ...]      one run, into runs/DATE/TIME_.../",
        "       snnctl -m KEY=A,B ...                     a sweep over the values, into multirun/",
        "       snnctl resume=RUN_DIR                     continue an interrupted run",
        "",
        "config groups (GROUP=OPTION):",
    ]
    for group, what in GROUPS:
        lines += textwrap.wrap(f"{what}: {', '.join(options(group))}", WIDTH,
                               initial_indent=f"  {group:<11} ", subsequent_indent=" " * 14)
    lines += [
        "",
        "main keys (KEY=VALUE; every node's fields: snnctl --cfg job, or the docs):",
        "  seed=0              seeds the plant and the controller",
        "  steps=5000          control steps of the run (50 Hz: 100 s)",
        "  episode_steps=0     restart the plate every N steps, weights kept (0: never)",
        "  checkpoint=RUN      start the controller from a run folder's weights",
        "  train.steps=N       train first (N env steps), then score `steps` from the result",
        "  serial.url=PORT     the plate of mode=serial (/dev/ttyUSB0, socket://..., a pty)",
        "  plots=true  progress=auto|bar|log|none  tb_every=500  checkpoint_every=1000",
        "  plant.<field>=V  task.<field>=V  controller.<field>=V  ppo.<field>=V  eval.<field>=V",
        "",
        "examples:",
        "  snnctl                                       the BDM-SNN learns online for 100 s",
        "  snnctl plant=turbulent task=robust seed=3    a disturbed plate, the robust task",
        "  snnctl controller=lqr                        a classical controller, same metrics",
        "  snnctl mode=ppo                              train PPO, then evaluate it",
        "  snnctl +experiment=cartpole                  the same network on CartPole-v1",
        "  snnctl -m seed=0,1,2 hydra/launcher=joblib   three seeds in parallel",
        "  snnctl mode=serial serial.url=/dev/pts/3 checkpoint=runs/.../RUN   a real plate",
        "",
        "other commands (each with --help):",
    ]
    lines += [f"  {name:<26} {what}" for name, what in OTHER_SCRIPTS]
    lines += [
        "",
        "Hydra's own flags: --cfg job (the composed config), --hydra-help, --info.",
        "Documentation: docs/ of the repository (mkdocs serve), or the README.",
    ]
    return "\n".join(lines)


def console_main() -> None:
    """Entry point of ``snnctl``."""
    if any(arg in HELP_FLAGS for arg in sys.argv[1:]):
        print(help_text())
        return
    from snnctl.cli import app  # (the library and Hydra: loaded only to run)

    app.console_main()


if __name__ == "__main__":
    console_main()
