"""Rigs: the simulated manipulator and the real one over UDP, behind one interface."""
