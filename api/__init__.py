"""The REST API (FastAPI on uvicorn) through which an engine-control client sets valve strategies and
requests transients. Built with the networked controller service."""
