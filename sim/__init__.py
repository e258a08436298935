"""FLIP/PIC liquid simulation on a MAC grid, in torch (Zhu & Bridson 2005).

Physics only: nothing here knows about editing or GUIs. The step is a
composition of named operators (see :mod:`sim.flip`)."""
