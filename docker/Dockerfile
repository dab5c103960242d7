# One image for the API (`ocptune serve`), the queue workers (`ocptune worker`) and
# optuna-dashboard (`ocptune dashboard`): docker/compose.yaml and docker/k8s/ run it with
# different commands. Build from the repository root:
#   docker build -f docker/Dockerfile -t ocptune:0.1.0 .
FROM python:3.11-slim

# gcc builds the servicer FMU (sim/fmu) and CasADi's JIT-compiled solvers at run time
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin ocptune \
    && mkdir /artifacts && chown ocptune:ocptune /artifacts

WORKDIR /src
COPY pyproject.toml README.md ./
COPY mpc mpc
COPY sim sim
COPY tuner tuner
COPY storage storage
COPY service service
# the README's install step, without -e: the image keeps no source tree to edit
RUN pip install --no-cache-dir . && rm -rf /src

USER ocptune
WORKDIR /home/ocptune
ENV OCPTUNE_CACHE=/home/ocptune/.cache/ocptune \
    PYTHONUNBUFFERED=1
# build the FMU once into the image's cache, so the first trial of a worker does not
RUN ocptune plant export /tmp/servicer.fmu && rm /tmp/servicer.fmu

# 8000: the API (`ocptune serve`), 8080: optuna-dashboard (`ocptune dashboard`)
EXPOSE 8000 8080
ENTRYPOINT ["ocptune"]
CMD ["--help"]
