# The serial link of mode=serial (snnctl.hardware.config.SerialConfig).
defaults:
  - /schema/serial/default@_here_
  - _self_
