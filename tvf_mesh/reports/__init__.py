"""Reports of a run: metrics and the paper's figures from a run file, the networked run's
link, timing and recorder figures, and the comparison with the digital twin (--compare-sim).

May import: tvf_mesh.sim, tvf_mesh.net, tvf_mesh.protocols, tvf_mesh.runfile, tvf_mesh.model
and below; not the agents (level 5).
"""
