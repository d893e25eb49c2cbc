"""The network edge: the msgpack wire format and its validation, the Zenoh key space, sessions
and links (transport), the wall-clock ticker, real-time scheduling, the Zenoh router.

May import: tvf_mesh.model and below (level 3, beside tvf_mesh.sim, which it does not import).
"""
