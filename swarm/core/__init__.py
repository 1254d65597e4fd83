"""The thesis's laws as pure functions: numpy and the standard library only, no I/O, no clocks.

Every law is written over leading batch axes ``...`` (one agent: ``()``; a simulator: ``(S, N)`` for
S seeds of N agents) and a neighbour axis ``M`` padded with a mask, so the distributed agent and the
in-process simulator call the same code.
"""
