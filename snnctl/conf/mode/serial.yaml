# The controller on a plate over a serial port (serial.url): a real rig or snnctl-emulator.
name: serial
