"""Byte-level device emulators on pseudo-terminals (notes/devices-safety.md §4, layer 4).

Each emulator serves the master end of a pty pair from a daemon thread and speaks exactly the
bytes of the real device, so the real driver opens the slave path with
``serial.serial_for_url(path)`` and needs no test-only code path (STYLE.md: emulated devices
match real devices one to one). :mod:`devices.emulators.pty` is the shared base with the
fault-injection knobs; :mod:`devices.emulators.rehastim1` and :mod:`devices.emulators.rehastim2`
emulate the Hasomed stimulators (ScienceMode 1 and 2); :mod:`devices.emulators.subject` puts one
simulated subject behind all of them (the stimulator's pulses move it, the sensors show it).
"""
