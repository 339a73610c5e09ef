"""An ARCOS robot emulator for tests and demos: ``python -m hal.arcos_emulator --pty``.

See hal.arcos_emulator.robot for what it emulates and hal.arcos_emulator.__main__ for
the command-line options.
"""

from hal.arcos_emulator.robot import ArcosEmulator, EmulatorOptions

__all__ = ["ArcosEmulator", "EmulatorOptions"]
