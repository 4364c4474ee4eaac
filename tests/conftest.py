"""Helpers shared by the test modules."""

import numpy as np

from snnctl.common import plaindata
from snnctl.controllers.base import CONTROLLERS, ControllerKind
from snnctl.controllers.bdm_snn import BDMSNNKind


def drive(ctl, env, obs, n):
    """``n`` closed-loop steps of controller ``ctl`` on vector env ``env`` from ``obs``, learning
    from each step's per-axis reward; returns (last observation, (n, B, 2) actions)."""
    acts = []
    for _ in range(n):
        a = ctl.predict(obs)
        acts.append(a)
        obs, _, term, _, info = env.step(a)
        ctl.observe(obs, info["axis_reward"], info, term)
    return obs, np.array(acts)


def register_snn_wrapper(name, wrap):
    """Register ``controller=<name>``: the BDM-SNN (its config from the spec) wrapped by
    ``wrap(controller, spec)``, whose result has the controller as ``inner`` (replacing an
    earlier registration of ``name``)."""

    class Wrapped(BDMSNNKind):
        def build(self, spec, run_dir):
            return wrap(super().build(spec, run_dir), spec)

        def set_learning(self, controller, flag):
            super().set_learning(controller.inner, flag)

        def is_learning(self, controller):
            return super().is_learning(controller.inner)

        def record(self, controller):
            return super().record(controller.inner)

        def warm_up(self, controller, obs, env_reward):
            super().warm_up(controller.inner, obs, env_reward)

        def meta(self, controller):
            return super().meta(controller.inner)

    Wrapped.name = name
    CONTROLLERS.unregister(name)
    CONTROLLERS.register(name, Wrapped())


def restored(controller):
    """A new BDM-SNN controller of ``controller``'s plant, task, config and seed with its
    ``state_dict`` loaded, through the plain data a checkpoint stores (as a resumed run)."""
    from snnctl.controllers.bdm_snn import BDMSNNController

    stored = plaindata.to_stored(plaindata.to_plain(controller.state_dict(), "state"))
    state = plaindata.from_plain(plaindata.from_stored(stored), dict, "state")
    copy = BDMSNNController(controller.plant, controller.decision, controller.config,
                            seed=controller.seed)
    copy.load_state_dict(state)
    return copy


def register_kind(name, build, base=ControllerKind, **attributes):
    """Register ``controller=<name>`` whose controllers ``build(spec)`` makes (a kind derived
    from ``base`` with ``attributes``), replacing an earlier registration of ``name``."""
    kind = type(f"{name}_kind", (base,), {"name": name, **attributes,
                                          "build": lambda self, spec, run_dir: build(spec)})
    CONTROLLERS.unregister(name)
    CONTROLLERS.register(name, kind())


class Payload:
    """Unpickling this creates the file ``path``: what a crafted checkpoint or model could do
    (the safety tests check that nothing snnctl reads ever builds one)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))
