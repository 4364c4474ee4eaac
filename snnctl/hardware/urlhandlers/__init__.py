"""pyserial protocol handlers of snnctl: ``serial.serial_for_url("<scheme>://...")`` imports
``protocol_<scheme>`` from each package in ``serial.protocol_handler_packages``; the link
(:func:`snnctl.hardware.link.open_port`) appends this package to that list before it opens a
port, so that ``serial.url=hil:///path/firmware.elf`` works wherever a port URL does.

* ``hil://`` (:mod:`.protocol_hil`): the reference plate firmware running in simavr,
  co-simulated with the project's plant.
"""

HANDLER_PACKAGE = __name__
"""The package name appended to ``serial.protocol_handler_packages``."""
