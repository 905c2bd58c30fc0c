# The image of the plant, coordinator and agent services of docker-compose.yml:
#   docker build -t cfot .   then   docker run --rm cfot simulate --quiet
FROM python:3.11-slim

# gcc and the C library headers: cfot.plant.compiled compiles CasADi's generated C at run
# time (without them it falls back to CasADi's virtual machine, slower).
RUN apt-get update \
 && apt-get install -y --no-install-recommends gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg \
    CFOT_CACHE=/cache

# The dependencies first, read from pyproject.toml, so that a change to the code does
# not download them again.
COPY pyproject.toml /tmp/cfot/pyproject.toml
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('/tmp/cfot/pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt \
 && rm /tmp/requirements.txt

# The project itself, installed (not editable) and its source removed.
COPY . /tmp/cfot
RUN pip install /tmp/cfot \
 && rm -rf /tmp/cfot \
 && mkdir -p "$CFOT_CACHE"

ENTRYPOINT ["cfot"]
CMD ["--help"]
