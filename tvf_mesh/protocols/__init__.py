"""The per-agent control law, compiled (numba): every protocol's tick, the networked follower's
whole period, delay prediction/compensation, the per-agent constants built from scenario and
gains, and the link impairment model the simulator and the agents both use. Pure: arrays in,
arrays out, no clock or I/O.

May import: tvf_mesh.model and below (level 2, beside tvf_mesh.runfile, which it does not
import).
"""
