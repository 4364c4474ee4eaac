"""Controllers behind one protocol: the spiking BDM-SNN, and fixed reference policies.

Baselines (PPO, PD, LQR) live in the top-level ``snnctl.baselines`` package and implement the same
:class:`~snnctl.controllers.base.Controller` protocol.
"""

from snnctl.controllers.base import Controller, RegionPolicyController, as_batch
from snnctl.controllers.bdm_snn import BDMSNNController  # noqa: F401  (the spiking controller, issue 3)

__all__ = ["Controller", "RegionPolicyController", "as_batch"]
