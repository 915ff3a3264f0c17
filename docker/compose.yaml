# ricl-serve and a simulated robot against it.
#
#   docker compose -f docker/compose.yaml up --build server          # the server alone
#   docker compose -f docker/compose.yaml run --rm sim-client        # one robot rollout
#
# GPU host: set RICL_DOCKERFILE=docker/Dockerfile.cuda and add a device reservation
# (see docs/DEPLOY.md). Untested here: no Docker engine; tests/test_docker_files.py
# checks this file parses and points at what exists.
name: ricl-serve

services:
  server:
    build:
      context: ..
      dockerfile: ${RICL_DOCKERFILE:-docker/Dockerfile.cpu}
    image: ricl-serve:${RICL_IMAGE_TAG:-cpu}
    ports:
      - "8000:8000"
      - "50051:50051"
    environment:
      RICL_DATA_DIR: /data
      RICL_GRPC_HOST: 0.0.0.0
      RICL_POLICY: ${RICL_POLICY:-ricl}
      RICL_API_KEYS: ${RICL_API_KEYS:-}
    volumes:
      - ricl-data:/data
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/healthz"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 3
    restart: unless-stopped

  sim-client:
    build:
      context: ..
      dockerfile: docker/Dockerfile.cpu
      args:
        EXTRAS: sim
    image: ricl-serve:sim
    environment:
      MUJOCO_GL: osmesa  # software rendering: no GPU needed in the sim container
      RICL_SIM_TASK: ${RICL_SIM_TASK:-put-pink-egg-in-bowl}
      RICL_API_KEY: ${RICL_API_KEY:-}
    # Teach the task first (20 scripted demos, uploaded; skipped when already there), then
    # run one rollout against the server.
    command:
      - sh
      - -c
      - >-
        python -m sim_client.collect --task $${RICL_SIM_TASK} --demos 20 --out /runs/demos
        --upload http://server:8000 &&
        python -m sim_client.run --server http://server:8000 --task $${RICL_SIM_TASK}
        --episodes 1 --video none --out /runs/sim
    volumes:
      - ricl-runs:/runs
    depends_on:
      server:
        condition: service_healthy
    profiles: ["sim"]

volumes:
  ricl-data:
  ricl-runs:
