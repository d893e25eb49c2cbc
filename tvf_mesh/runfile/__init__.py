"""Run files: MCAP writing and reading (the channel layout every reader sees), the run manifest,
recovery of truncated or multi-part runs, progress bars. The I/O the simulator, the recorder and
the reports share.

May import: tvf_mesh.model and below (level 2, beside tvf_mesh.protocols, which it does not
import).
"""
