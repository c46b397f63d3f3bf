# sqpd scaled out behind a Zenoh router mesh:
#   export SQPD_AUTH_TOKEN=<a long random secret>; docker compose up --build
#   SQPD_REPLICAS=4 docker compose up --build        # more replicas (default 2)
#
#   zenoh   eclipse/zenoh router (zenohd): Zenoh on 7447 (published: robots connect here); its
#           REST plugin on 8000 serves the healthcheck inside the compose network only
#   zenoh2  a second router, meshed with the first (published on 7448): either may go
#   sqpd    SQPD_REPLICAS replicas in Zenoh client mode, given both routers; each serves as
#           replica <its container hostname> (sqpd serve --replica-id): complete queryables on
#           sqpd/v1/<op> and sqpd/v1/replica/<id>/<op>, a liveliness token, a 2 s link lease.
#           HTTP (8000) is stateless: inside the network "sqpd" resolves to every replica
#           (Docker's DNS round robin); put any load balancer in front to publish it
#   demo    a one-shot client: one repulse over HTTP, then the same through the SDK's
#           ZenohClient given both routers (it spreads requests over the live replicas and
#           names the one that answered)
#
# The bearer token comes from the environment (compose refuses to start without it): HTTP wants
# "Authorization: Bearer <token>", every Zenoh query carries it as its attachment, and the
# service refuses to serve beyond loopback without one. The routers check no token: the replicas
# check it and sign their answers. Every container runs read-only, with no capabilities, no
# privilege escalation, and memory and process limits (x-hardening below).
#
# Images are pinned by tag. To pin them by digest (not done here: this repository is built
# offline), look the digest up once and append it to the tag:
#   docker buildx imagetools inspect eclipse/zenoh:1.10.2   # "Digest: sha256:..."
#   image: eclipse/zenoh:1.10.2@sha256:<digest>
# and likewise PYTHON_IMAGE in the Dockerfile (python:3.11-slim-bookworm@sha256:<digest>).
#
# Startup order: both routers healthy (REST answers) -> the replicas healthy (/readyz: models
# loaded and warm, the image's HEALTHCHECK) -> demo. List settings are JSON in the environment
# (pydantic-settings). Without zenohd, `sqpd router --listen tcp/0.0.0.0:7447 [--connect ...]`
# routes the same way (`sqpd router --print-config` prints its configuration for zenohd).
name: sqpd

x-hardening: &hardening
  read_only: true
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  tmpfs: [/tmp]
  pids_limit: 256

services:
  zenoh:
    <<: *hardening
    # Pinned to the Zenoh release of the Python wheel the service is tested with (1.10.x);
    # by tag, see the header for the digest.
    image: eclipse/zenoh:1.10.2
    init: true
    # A 2 s link lease, as `sqpd router`: a hung peer is dropped within about that time.
    command: ["--listen", "tcp/0.0.0.0:7447", "--rest-http-port", "8000",
              "--cfg", "transport/link/tx/lease:2000"]
    environment:
      RUST_LOG: info
    mem_limit: 512m
    ports:
      - "7447:7447"  # the REST port (8000) is not published
    healthcheck:
      # Alpine image: busybox wget, no curl. Any admin-space GET answers 200 once zenohd is up.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 5s
    restart: unless-stopped

  zenoh2:
    <<: *hardening
    # The second router of the mesh: it connects to the first (zenohd retries until it is up).
    image: eclipse/zenoh:1.10.2
    init: true
    command: ["--listen", "tcp/0.0.0.0:7447", "--connect", "tcp/zenoh:7447",
              "--rest-http-port", "8000", "--cfg", "transport/link/tx/lease:2000"]
    environment:
      RUST_LOG: info
    mem_limit: 512m
    ports:
      - "7448:7447"  # the REST port (8000) is not published
    healthcheck:
      # Alpine image: busybox wget, no curl. Any admin-space GET answers 200 once zenohd is up.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 5s
    depends_on:
      zenoh:
        condition: service_healthy
    restart: unless-stopped

  sqpd:
    <<: *hardening
    build:
      context: .
      dockerfile: Dockerfile
    image: sqpd:0.1.0
    init: true
    mem_limit: 3g
    deploy:
      replicas: ${SQPD_REPLICAS:-2}
    environment:
      SQPD_AUTH_TOKEN: ${SQPD_AUTH_TOKEN:?set SQPD_AUTH_TOKEN to a long random secret}
      SQPD_ZENOH_MODE: client
      SQPD_ZENOH_CONNECT: '["tcp/zenoh:7447", "tcp/zenoh2:7447"]'
      SQPD_ZENOH_PREFIX: sqpd/v1
      SQPD_MAX_DELAY_MS: "2"
      SQPD_TORCH_THREADS: "1"
    # One replica id per container: its hostname (Docker sets HOSTNAME to the container id).
    command:
      - sh
      - -c
      - exec sqpd serve --host 0.0.0.0 --port 8000 --replica-id "$$HOSTNAME" --log-level info
    depends_on:
      zenoh:
        condition: service_healthy
      zenoh2:
        condition: service_healthy
    # The healthcheck (GET /readyz) comes from the image; restated here with a longer start.
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2)
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 90s
    restart: unless-stopped

  demo:
    <<: *hardening
    image: sqpd:0.1.0
    mem_limit: 1g
    depends_on:
      sqpd:
        condition: service_healthy
    environment:
      SQPD_DEMO_TOKEN: ${SQPD_AUTH_TOKEN:?set SQPD_AUTH_TOKEN to a long random secret}
      SQPD_DEMO_URL: http://sqpd:8000
      SQPD_DEMO_ZENOH_MODE: client
      SQPD_DEMO_ZENOH_CONNECT: '["tcp/zenoh:7447", "tcp/zenoh2:7447"]'
      SQPD_DEMO_PREFIX: sqpd/v1
    restart: "no"
    command:
      - python
      - -c
      - |
        import json, os
        import httpx
        box = {"size": [0.04, 0.03, 0.02], "exponents": [0.2, 0.2]}
        cylinder = {"size": [0.03, 0.03, 0.02], "exponents": [0.2, 1.0]}
        up = [0.0, 0.0, 0.0, 1.0]
        objects = [
            {"shape": box, "pose": {"position": [0.0, 0.0, 0.02], "orientation": up}},
            {"shape": cylinder, "pose": {"position": [0.06, 0.01, 0.02], "orientation": up}},
        ]
        request = {"objects": objects}
        def report(transport, answer):
            for i, o in enumerate(answer["objects"]):
                before = 1e3 * o["penetration"]["before"]["max_depth"]
                after = 1e3 * o["penetration"]["repulsed"]["max_depth"]
                print(f"{transport}: object {i}: depth {before:.1f} mm -> {after:.1f} mm")
        url = os.environ["SQPD_DEMO_URL"]
        token = os.environ.get("SQPD_DEMO_TOKEN") or None
        headers = {"authorization": "Bearer " + token} if token else {}
        r = httpx.post(url + "/v1/repulse", json=request, headers=headers, timeout=30.0)
        r.raise_for_status()
        report("http", r.json())
        from sqpd.client.zenoh_client import ZenohClient
        endpoints = json.loads(os.environ["SQPD_DEMO_ZENOH_CONNECT"])
        mode = os.environ["SQPD_DEMO_ZENOH_MODE"]
        prefix = os.environ["SQPD_DEMO_PREFIX"]
        with ZenohClient(endpoints, mode=mode, prefix=prefix, token=token, timeout=30.0) as zc:
            answer = zc.repulse(request)
            delivery = zc.delivery(answer)
            report("zenoh", answer.model_dump(mode="json"))
            where = f"replica {delivery.replica}" if delivery and delivery.replica else prefix
            print(f"zenoh: answered by {where}; live replicas: {zc.replicas.live()}")
        print("demo: ok")
