# The stagehil product image: every service of compose.yaml but the router runs `stagehil ...`.
FROM python:3.11-slim

# gcc builds the stage FMU from the C source that ships in the package
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /src
COPY pyproject.toml README.md MANIFEST.in ./
COPY services ./services
COPY api ./api
COPY stage_fmu ./stage_fmu
RUN pip install --no-cache-dir . && rm -rf /src

RUN useradd --create-home stagehil && mkdir /data && chown stagehil /data
USER stagehil
WORKDIR /home/stagehil
ENV STAGEHIL_CACHE=/home/stagehil/.cache/stagehil RERUN_ANALYTICS=0
# build the FMU once, into the image's cache
RUN stagehil fmu build
VOLUME /data
ENTRYPOINT ["stagehil"]
CMD ["--help"]
