"""tcc-hil TCU: torque-converter-clutch slip control over CAN.

Beneath it, shared with the plant emulator, :mod:`tcc_shared` (physics, the CAN contract, node shells).
Here, downwards:

* :mod:`tcu.cli` -- the ``tcu`` console command;
* :mod:`tcu.service` -- the TCU core wiring :mod:`tcu.modes` (the mode state machine), :mod:`tcu.rx_checks`
  (receive checks and plausibility rules), :mod:`tcu.plausibility` (model residual, frozen values),
  :mod:`tcu.handover` (engagement and the learning gate), :mod:`tcu.frames` (the frames it sends);
  :mod:`tcu.uds` / :mod:`tcu.isotp` (diagnostics);
* :mod:`tcu.controllers` -- pure controller objects (``reset()``, ``step(...)``).
"""

__version__ = "0.1.0"
