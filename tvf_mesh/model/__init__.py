"""The problem as the paper states it, and nothing that runs: scenario objects, the topology TOML
format and its safe expressions, formation shapes h_i(t), the plants (linear, unicycle), an
agent's local view of the scenario, the assumption checks and the gain design (LMIs,
certificates, the on-disk gains cache).

May import: tvf_mesh (root), tvf_mesh.errors, tvf_mesh.jit. Level 1 of the layers
(docs/design.md §5; tests/unit/test_layers.py).
"""
