# One image for every service of a tvf_mesh deployment (router, recorder, leader, followers); the
# service's command line picks the role. Build context: the project root (docker-compose.yml sets it).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY tvf_mesh ./tvf_mesh
COPY topologies ./topologies
RUN pip install . \
 # compile the protocol step into numba's on-disk cache once, not in every container at start
 && python -c "from tvf_mesh.agents.launch import warm_compiled; from tvf_mesh.agents.runtime import RunSettings; from tvf_mesh.model.design import design; from tvf_mesh.model.topology import load_scenario; sc = load_scenario('topologies/example1.toml'); warm_compiled(sc, design(sc), RunSettings())"

# the plan's working directory: configs are mounted here, the recording volume at /tvf/data
WORKDIR /tvf
ENTRYPOINT ["tvf"]
