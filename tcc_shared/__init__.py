"""The layer beneath both nodes: what the TCU and the plant emulator share and neither owns.

* :mod:`tcc_shared.physics` -- the nominal parameters, the converter and clutch equations, the linear model;
* :mod:`tcc_shared.contract` -- the DBC, its codec (E2E profile 1) and SecOC;
* :mod:`tcc_shared.node` -- opening a bus, the schedulers (the only clock readers), the command-line options
  every node shares;
* :mod:`tcc_shared.units`, :mod:`tcc_shared.errors`.

It imports neither ``tcu`` nor ``plant_emulator``.
"""
