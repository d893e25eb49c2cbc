# One image for every service of a tvf_mesh deployment (router, recorder, leader, followers); the
# service's command line picks the role. Build context: the project root (docker-compose.yml sets it).
#
# BASE: any image with python3 (3.11) and its venv module. The default is the official one, for a
# machine that reaches a registry; behind a firewall, build one from Debian packages first
# (deploy/base-image.sh, tag tvf-base:bookworm) and pass --build-arg BASE=tvf-base:bookworm.
# Packages come from the index unless deploy/wheels/ holds a wheelhouse (`pip wheel --wheel-dir
# deploy/wheels .` on a host that reaches the index; ./dev compose-check makes it): then nothing is
# fetched at build time. Written for the classic builder as well as BuildKit (Debian's docker.io).
ARG BASE=python:3.11-slim

# The dependencies, in a stage of their own: a change to the package's sources reuses it (the
# classic builder caches a stage's layers, and the COPY --from below by content).
FROM ${BASE} AS deps
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/tvf
COPY deploy/wheels/ /wheels/
RUN if ls /wheels/*.whl >/dev/null 2>&1; then \
        /opt/tvf/bin/pip install --no-index --find-links /wheels /wheels/*.whl && touch /opt/tvf/.wheelhouse; \
    fi

FROM ${BASE}
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
COPY --from=deps /opt/tvf /opt/tvf
# `python` and `tvf` on every base (a Debian base has only python3); the healthchecks call python
ENV PATH=/opt/tvf/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin PYTHONUNBUFFERED=1
COPY pyproject.toml README.md /src/
COPY tvf_mesh /src/tvf_mesh
# with a wheelhouse the dependencies are in place: the package alone, built offline
RUN if [ -f /opt/tvf/.wheelhouse ]; then \
        pip install --no-index --no-deps --no-build-isolation /src; \
    else \
        pip install /src; \
    fi
COPY topologies /src/topologies
# compile the protocol steps into numba's on-disk cache once, not in every container at start;
# deploy/numba-seed/ holds what the host compiled from these very sources (./dev compose-check
# copies it; numba checks every file's content, so a stale or empty seed only costs compile time)
COPY deploy/numba-seed/ /root/.cache/tvf_mesh/
RUN python -c "from tvf_mesh.agents.launch import warm_compiled; from tvf_mesh.agents.runtime import RunSettings; from tvf_mesh.model.design import design; from tvf_mesh.model.topology import load_scenario; sc = load_scenario('/src/topologies/example1.toml'); warm_compiled(sc, design(sc), RunSettings())"

# the plan's working directory: configs are mounted here, the recording volume at /tvf/data
WORKDIR /tvf
ENTRYPOINT ["tvf"]
