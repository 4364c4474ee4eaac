# The serial link of mode=serial (snnctl.hardware.config.SerialConfig).
defaults:
  - serial_schema
  - _self_
