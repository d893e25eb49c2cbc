"""The run manifest: what a run file (MCAP metadata and attachment) says about the run that wrote it,
whichever wrote it (the simulator, the recorder of a networked run): scenario, protocol, gains,
settings, package versions. :mod:`tvf_mesh.runfile.recording` stores it; the reports and the twin
read it back."""

from __future__ import annotations

from typing import Any

from tvf_mesh.model.design import Gains, gains_to_json
from tvf_mesh.model.scenario import Scenario


def manifest(scenario: Scenario, gains: Gains, settings: dict[str, Any], source: str) -> dict[str, Any]:
    """The manifest of a run of ``scenario`` with ``gains``; ``source``: "simulator" or "network"."""
    import importlib.metadata as md

    versions: dict[str, str | None] = {}
    for pkg in ("tvf_mesh", "numpy", "scipy", "numba", "cvxpy", "mcap", "msgpack", "eclipse-zenoh"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    spec = scenario.protocol
    return {
        "format": "tvf_mesh.run/1",
        "source": source,
        "swarm": scenario.name,
        "scenario": {"name": scenario.name, "path": scenario.path, "toml": scenario.source_text},
        "protocol": {
            "name": spec.name, "variant": settings.get("variant", spec.variant), "beta": spec.beta,
            "delta": spec.delta, "epsilon": spec.epsilon, "rho": spec.rho,
        },
        "gains": gains_to_json(gains),
        "settings": settings,
        "segments": list(scenario.shape.segment_starts()),
        "followers": list(scenario.graph.followers),
        "leader": scenario.graph.leader,
        "plant": scenario.dynamics.plant,
        "report": {"position": list(scenario.report.position), "snapshots": list(scenario.report.snapshots)},
        "versions": versions,
    }


__all__ = ["manifest"]
