"""Controllers behind one protocol (:class:`~snnctl.controllers.base.Controller`) and the
registry of their kinds (:data:`~snnctl.controllers.base.CONTROLLERS`): the spiking BDM-SNN
(:mod:`.bdm_snn`), a fixed reference policy (:mod:`.region_policy`); the baselines (PPO, PD,
LQR) are kinds of :mod:`snnctl.baselines`."""

from snnctl.controllers.base import CONTROLLERS, Controller, ControllerKind

__all__ = ["CONTROLLERS", "Controller", "ControllerKind"]
