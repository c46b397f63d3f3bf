# sqpd behind a Zenoh router:  export SQPD_AUTH_TOKEN=<a long random secret>; docker compose up --build
#
#   zenoh  eclipse/zenoh router (zenohd): Zenoh on 7447 (published: robots connect here); its
#          REST plugin on 8000 serves the healthcheck inside the compose network only
#   sqpd   the service in Zenoh client mode, connected to the router; HTTP on host port 8000
#   demo   a one-shot client: one repulse request over HTTP, the same over Zenoh via the router
#
# The bearer token comes from the environment (compose refuses to start without it): HTTP wants
# "Authorization: Bearer <token>", every Zenoh query carries it as its attachment, and the
# service refuses to serve beyond loopback without one. Every container runs read-only, with no
# capabilities, no privilege escalation, and memory and process limits (x-hardening below).
#
# Images are pinned by tag. To pin them by digest (not done here: this repository is built
# offline), look the digest up once and append it to the tag:
#   docker buildx imagetools inspect eclipse/zenoh:1.10.2   # "Digest: sha256:..."
#   image: eclipse/zenoh:1.10.2@sha256:<digest>
# and likewise PYTHON_IMAGE in the Dockerfile (python:3.11-slim-bookworm@sha256:<digest>).
#
# Startup order: zenoh healthy (REST answers) -> sqpd healthy (/readyz: models loaded and warm,
# the image's HEALTHCHECK) -> demo. List settings are JSON in the environment (pydantic-settings).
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
    command: ["--listen", "tcp/0.0.0.0:7447", "--rest-http-port", "8000"]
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

  sqpd:
    <<: *hardening
    build:
      context: .
      dockerfile: Dockerfile
    image: sqpd:0.1.0
    init: true
    mem_limit: 3g
    environment:
      SQPD_AUTH_TOKEN: ${SQPD_AUTH_TOKEN:?set SQPD_AUTH_TOKEN to a long random secret}
      SQPD_ZENOH_MODE: client
      SQPD_ZENOH_CONNECT: '["tcp/zenoh:7447"]'
      SQPD_ZENOH_PREFIX: sqpd/v1
      SQPD_MAX_DELAY_MS: "2"
      SQPD_TORCH_THREADS: "1"
    ports:
      - "8000:8000"
    depends_on:
      zenoh:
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
      SQPD_DEMO_ZENOH_CONNECT: '["tcp/zenoh:7447"]'
      SQPD_DEMO_PREFIX: sqpd/v1
    restart: "no"
    command:
      - python
      - -c
      - |
        import json, os
        import httpx, zenoh
        from sqpd.client import codec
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
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(os.environ["SQPD_DEMO_ZENOH_MODE"]))
        conf.insert_json5("connect/endpoints", os.environ["SQPD_DEMO_ZENOH_CONNECT"])
        conf.insert_json5("scouting/multicast/enabled", "false")
        key = os.environ["SQPD_DEMO_PREFIX"] + "/repulse"
        with zenoh.open(conf) as session:
            payload = codec.encode(request, codec.MSGPACK)
            replies = list(session.get(key, payload=payload, attachment=token, timeout=30.0))
            if len(replies) != 1 or replies[0].ok is None:
                raise SystemExit(f"zenoh {key}: no answer ({len(replies)} replies)")
            report("zenoh", codec.decode(replies[0].ok.payload.to_bytes()))
        print("demo: ok")
