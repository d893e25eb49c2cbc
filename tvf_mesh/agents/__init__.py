"""Networked processes: the leader's and followers' steps and runtime, the recorder, the local
launcher (``tvf swarm``).

May import: tvf_mesh.net, tvf_mesh.protocols, tvf_mesh.runfile, tvf_mesh.model and below;
never the simulator (level 4).
"""
