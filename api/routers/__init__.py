"""One router per resource, all mounted under /api/v1 (see api.app)."""
from api.routers import cycles, emulator, presets, rig, strategy, transients

ALL = (rig.router, presets.router, strategy.router, transients.router, cycles.router, emulator.router)
