"""The REST API (FastAPI on uvicorn) through which an engine-control client reads the rig, sets valve
strategies, requests transients, follows the cycle summaries and, with the emulator as the plant, sets
its speed and faults. `ffva api` runs it; api.app.create_app(settings) builds it.

Layout: settings (what and where), app (lifespan: zenoh session, summary subscriber, clients), client
(controller RPC and plant control over zenoh, off the event loop), summaries (last N cycle summaries,
SSE fan-out), deps (shared state as dependencies), auth (bearer token on writes), errors (domain errors
-> HTTP in one place), schemas (pydantic models per direction), routers/ (one per resource).
"""
