"""tcc-hil plant emulator: nonlinear torque converter + clutch + engine + vehicle + reluctor sensors.

It speaks the TCU's CAN contract (imports :mod:`tcc_shared.contract.codec`); the TCU never imports this package.
"""
