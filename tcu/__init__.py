"""tcc-hil TCU: torque-converter-clutch slip control over CAN.

Layers (dependency direction downwards):

* :mod:`tcu.params`, :mod:`tcu.linear_model`, :mod:`tcu.clutch` -- nominal physics the TCU designs from;
* :mod:`tcu.controllers` -- pure controller objects (``reset()``, ``step(...)``);
* :mod:`tcu.codec` -- the DBC-driven CAN contract (E2E, validity);
* :mod:`tcu.service` -- the TCU core (state machine) and :mod:`tcu.scheduler` (the only clock reader);
* :mod:`tcu.cli` -- the ``tcu`` console command.
"""

__version__ = "0.1.0"
