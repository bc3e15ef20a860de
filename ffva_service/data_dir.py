"""A controller's data directory: its layout, and the one place that reads and writes its files.

    <dir>/models/<valve>.json           the four design models (DesignModel JSON), one per valve
    <dir>/models/identification.json    what `ffva identify` measured, fitted and chose (its q cut-off)
    <dir>/memory.json                   the learned corrections (the memory bank)
    <dir>/integrators.json              the dwell integrators at the last save
    <dir>/strategy.json                 the strategy in force at the last save

`ffva controller` builds its controller from one (service.build_controller) and saves into it while it
runs; `ffva identify` writes its models and report into a models directory (`save_identified`);
`ffva model` and `ffva design` write and read bare model directories (`save_models`, `load_models`). Every file is
written through rig.write_atomic: a kill at any moment leaves the previous file or the new one, whole.
Errors are ValueError (or OSError from the file system) with the file's path in the message.
"""
from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from ffva_service.design_model import DesignModel
from ffva_service.memory import MemoryBank
from ffva_service.rig import VALVE_NAMES, write_atomic
from ffva_service.strategy import PRESETS, Strategy, StrategyError, preset

log = logging.getLogger(__name__)

MODELS = "models"
IDENTIFICATION = "identification.json"
MEMORY = "memory.json"
INTEGRATORS = "integrators.json"
STRATEGY = "strategy.json"

# The models a data dir starts with when it has none: a callable from the tick rate (Hz) to the four
# design models. The tools pass the built-in emulator's linearisation; the core knows no plant.
BuiltinModels = Callable[[float], Mapping[str, DesignModel]]


# ------------------------------------------------------------------------------------ JSON files
def _read_json(path: Path, what: str):
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what} file {path}: not JSON ({exc.msg} at line {exc.lineno})") from None


def _write_json(path: Path, data) -> None:
    write_atomic(path, json.dumps(data, indent=1))


# ------------------------------------------------------------------------------------ models
def load_model(path: str | Path) -> DesignModel:
    """One design model file."""
    return DesignModel.from_dict(_read_json(Path(path), "model"))


def save_model(model: DesignModel, path: str | Path) -> None:
    write_atomic(path, json.dumps(model.to_dict(), indent=2) + "\n")


def save_models(models: Mapping[str, DesignModel], directory: str | Path) -> list[Path]:
    """models/<valve>.json for each model; returns the paths written."""
    paths = []
    for valve, model in models.items():
        path = Path(directory) / f"{valve}.json"
        save_model(model, path)
        paths.append(path)
    return paths


def load_models(directory: str | Path, *, fs_hz: float | None = None) -> dict[str, DesignModel]:
    """The four design models of a models directory, each checked to be its valve's (and, with fs_hz,
    to be for that tick rate)."""
    directory = Path(directory)
    models = {}
    for valve in VALVE_NAMES:
        path = directory / f"{valve}.json"
        if not path.exists():
            raise ValueError(f"no model file {path}")
        model = load_model(path)
        if model.valve != valve:
            raise ValueError(f"model file {path} holds the model of {model.valve}")
        if fs_hz is not None and abs(model.fs_hz - fs_hz) > 1e-9 * fs_hz:
            raise ValueError(f"model file {path} is for {model.fs_hz:g} Hz, the controller runs at"
                             f" {fs_hz:g} Hz (use --rate-hz {model.fs_hz:g}, or another data dir)")
        models[valve] = model
    return models


def identified_q_cutoff_hz(models_dir: str | Path, fs_hz: float) -> float | None:
    """The q cut-off `ffva identify` chose for the models in models_dir (its identification.json), or
    None when there is none (the models were not identified, or no q met its margin). ValueError if the
    file is there but unreadable or the cut-off is not a number below half the tick rate."""
    path = Path(models_dir) / IDENTIFICATION
    if not path.exists():
        return None
    try:
        chosen = json.loads(path.read_text())["q"]["chosen_q_cutoff_hz"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: no q.chosen_q_cutoff_hz ({exc})") from None
    if chosen is None:
        return None
    if type(chosen) not in (int, float) or not 0 < chosen < fs_hz / 2:
        raise ValueError(f"{path}: q.chosen_q_cutoff_hz must be a number in (0, {fs_hz / 2:g}) Hz, got {chosen!r}")
    return float(chosen)


def save_identified(models_dir: str | Path, models: Mapping[str, DesignModel], report: dict) -> list[str]:
    """`ffva identify`'s result: the model files, then identification.json (the report, with "files"
    naming all of them) last, so a directory with an identification.json has its models. Returns the
    paths written."""
    files = [str(path) for path in save_models(models, models_dir)]
    path = Path(models_dir) / IDENTIFICATION
    report["files"] = files + [str(path)]
    write_atomic(path, json.dumps(report, allow_nan=False) + "\n")
    return report["files"]


# ------------------------------------------------------------------------------------ memory, strategy
def load_memory(path: str | Path) -> MemoryBank:
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"memory file {path}: not JSON ({exc.msg})") from None
    return MemoryBank.from_dict(data)


def save_memory(bank: MemoryBank, path: str | Path) -> None:
    write_atomic(path, json.dumps(bank.to_dict()))


def load_strategy(spec: str) -> Strategy:
    """A preset name or a JSON strategy file ({"name", "valves"}); ValueError otherwise."""
    if spec in PRESETS:
        return preset(spec)
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"--strategy {spec!r}: no preset or file of that name; presets are {', '.join(PRESETS)}")
    try:
        return Strategy.from_dict(_read_json(path, "strategy"))
    except StrategyError as exc:
        raise ValueError(f"strategy file {path}: {exc}") from None


# ------------------------------------------------------------------------------------ one data dir
class DataDir:
    """One controller's data directory (see the module's docstring for its files)."""

    @classmethod
    def of(cls, data_dir: str | Path | None, rig: str) -> "DataDir":
        """The --data-dir given, else data/<rig> under the working directory (the commands' default)."""
        return cls(Path(data_dir) if data_dir is not None else Path("data") / rig)

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.models_dir = self.root / MODELS
        self.memory_path = self.root / MEMORY
        self.integrators_path = self.root / INTEGRATORS
        self.strategy_path = self.root / STRATEGY

    def load_models(self, fs_hz: float, *, builtin: BuiltinModels | None = None) -> tuple[dict, list[str]]:
        """The four design models; with `builtin`, the missing ones are written first from builtin(fs_hz)
        (without it a missing one is a ValueError). Returns (models, valves whose files were written)."""
        missing = [v for v in VALVE_NAMES if not (self.models_dir / f"{v}.json").exists()]
        if missing and builtin is not None:
            built = builtin(fs_hz)
            for valve in missing:
                save_model(built[valve], self.models_dir / f"{valve}.json")
        return load_models(self.models_dir, fs_hz=fs_hz), missing if builtin is not None else []

    def q_cutoff_hz(self, fs_hz: float) -> float | None:
        return identified_q_cutoff_hz(self.models_dir, fs_hz)

    def load_memory(self) -> tuple[MemoryBank, str | None]:
        """The memory bank, empty if there is none. An unreadable file is moved aside (kept for a look)
        and the bank starts empty: returns (bank, what was wrong or None)."""
        if not self.memory_path.exists():
            return MemoryBank(), None
        try:
            return load_memory(self.memory_path), None
        except (ValueError, OSError) as exc:
            aside = self.set_aside(self.memory_path, "bad")
            log.warning("memory file %s unreadable (%s): moved to %s, starting without memories",
                        self.memory_path, exc, aside)
            return MemoryBank(), f"{exc} (moved to {aside.name})"

    def set_aside(self, path: Path, why: str) -> Path | None:
        """Move one of this dir's files out of the way, kept as <name>.<why>-<UTC time> beside it (for a
        look, or to be put back by hand). Returns the new path, or None when there was no file."""
        if not path.exists():
            return None
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        aside, n = path.with_name(f"{path.name}.{why}-{stamp}"), 1
        while aside.exists():
            aside, n = path.with_name(f"{path.name}.{why}-{stamp}-{n}"), n + 1
        os.replace(path, aside)
        return aside

    def set_aside_memories(self, bank: MemoryBank, why: str) -> Path:
        """Some memories kept out of use: written as memory.json.<why>-<UTC time> (the memory file's
        format, so that one can look at them or put them back by hand)."""
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        path, n = self.memory_path.with_name(f"{MEMORY}.{why}-{stamp}"), 1
        while path.exists():
            path, n = self.memory_path.with_name(f"{MEMORY}.{why}-{stamp}-{n}"), n + 1
        save_memory(bank, path)
        return path

    def set_aside_learned(self) -> list[Path]:
        """memory.json and integrators.json set aside ("reset"): the controller starts without learned
        state. Returns where they went."""
        return [p for p in (self.set_aside(self.memory_path, "reset"), self.set_aside(self.integrators_path, "reset"))
                if p is not None]

    def load_strategy(self) -> Strategy | None:
        """strategy.json, or None when there is none."""
        return load_strategy(str(self.strategy_path)) if self.strategy_path.exists() else None

    def load_integrators(self) -> dict | None:
        """integrators.json as read (the controller checks it), or None when there is none."""
        return json.loads(self.integrators_path.read_text()) if self.integrators_path.exists() else None

    def save_memory(self, bank: MemoryBank) -> None:
        save_memory(bank, self.memory_path)

    def save_strategy(self, strategy: dict) -> None:
        _write_json(self.strategy_path, strategy)

    def save_integrators(self, held: dict) -> None:
        _write_json(self.integrators_path, held)
