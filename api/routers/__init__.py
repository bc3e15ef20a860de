"""One router per resource, all mounted under /api/v1 (see api.app)."""
from api.routers import cycles, emulator, learned, models, presets, recordings, rig, strategy, traces, transients

ALL = (rig.router, presets.router, strategy.router, transients.router, cycles.router, traces.router,
       emulator.router, models.router, learned.router, recordings.router)
