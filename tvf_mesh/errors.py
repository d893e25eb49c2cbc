"""One exception hierarchy. Every message says what was expected and what was found."""

from __future__ import annotations


class TvfError(Exception):
    """Root of every error tvf_mesh raises on purpose."""


class TopologyError(TvfError):
    """A topology file is malformed: names the file, the field, what was expected and what was found."""


class ExpressionError(TopologyError):
    """An expression of t (shape, leader input) is unsafe or malformed."""


class AssumptionError(TvfError):
    """An assumption of the chosen theorem fails: names the assumption and the offending agents/edges."""

    def __init__(self, message: str, failures: list[str] | None = None) -> None:
        super().__init__(message)
        self.failures: list[str] = list(failures or [])


class DesignError(TvfError):
    """A gain design step failed (infeasible LMI with solver status, placement failure, ...)."""


class SimulationError(TvfError):
    """The simulator cannot run the request (bad option, numerical divergence)."""


class SimulationDiverged(SimulationError):
    """The simulated state became non-finite: a prediction (the configuration is unstable at this
    step or under these links), not a malformed request; ``t`` is the first step that was."""

    def __init__(self, message: str, t: float) -> None:
        super().__init__(message)
        self.t = t


class RecordingError(TvfError):
    """An MCAP file cannot be written or read as a tvf_mesh run."""


class WireError(TvfError):
    """A wire message was rejected by the decoder."""


class TransportError(TvfError):
    """A Zenoh session cannot be configured or opened, or a swarm member never showed up."""


class AgentError(TvfError):
    """An agent process cannot start or run (missing in-neighbours, no epoch, bad settings)."""


class DeployError(TvfError):
    """A deployment plan or compose file cannot be made (no leader, subnet too small, bad paths)."""


class SecurityError(TvfError):
    """Certificates or the access-control configuration cannot be made (openssl missing or failing,
    a principal unknown to the topology, a certificate that does not match its principal)."""


class LabError(TvfError):
    """The network-namespace lab cannot run (not root, iproute2 missing, a setup command failed)."""
