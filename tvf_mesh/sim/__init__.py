"""The centralised simulator (the digital twin) and the metric definitions a run is judged by.

May import: tvf_mesh.protocols, tvf_mesh.runfile, tvf_mesh.model and below (level 3, beside
tvf_mesh.net, which it does not import).
"""
