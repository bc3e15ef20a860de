"""`ffva record`: arm a recording over REST, follow it with a progress line, download its takes.

The recording itself is the API's (POST /recordings): this only builds the spec from the command line
(or takes a spec file), arms it, fires a manual trigger on Enter, polls its state, and saves each
written take's .mf4 into the output directory under its own name (beside it as a hidden .part first).
Ctrl-C stops the recording (the take running is written with what it has) and saves what was taken.
"""
from __future__ import annotations

import json
import select
import sys
import time
from collections.abc import Callable
from pathlib import Path

from api.rest_client import RigClient
from ffva_service.recording.spec import trigger_from_json

POLL_S = 0.25


class RecordFailed(Exception):
    """The recording ended without a take written (it failed, or was stopped before it started)."""


def spec_from_args(args) -> dict:
    """The POST /recordings body from `ffva record`'s options (a --spec file as it is, the options over it)."""
    spec: dict = {}
    if args.spec:
        try:
            spec = json.loads(Path(args.spec).read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"--spec {args.spec}: {exc}") from None
        if type(spec) is not dict:
            raise ValueError(f"--spec {args.spec}: not a JSON object")
    if args.start is not None or "start" not in spec:
        on = args.start or "now"
        trigger: dict = {"on": on}
        if on == "transient" and args.transient_kind:
            trigger["kind"] = args.transient_kind
        if on == "fault" and args.fault:
            trigger["faults"] = list(args.fault)
        if on == "threshold":
            if args.channel is None or (args.above is None) == (args.below is None):
                raise ValueError("--start threshold needs --channel and one of --above / --below")
            trigger["channel"] = args.channel
            trigger["above" if args.above is not None else "below"] = args.above if args.above is not None else args.below
            trigger["abs"] = bool(args.abs)
        spec["start"] = trigger
    if args.stop_manual:
        spec["stop"] = {"on": "manual"}
    for option, field in (("pre", "pre_s"), ("post", "post_s"), ("duration", "duration_s"), ("repeat", "repeat"),
                          ("max_bytes", "max_bytes"), ("name", "name")):
        value = getattr(args, option)
        if value is not None:
            spec[field] = value
    return spec


def _enter_pressed() -> bool:
    if not sys.stdin.isatty():
        return False
    ready, _, _ = select.select([sys.stdin], [], [], 0)
    if ready:
        sys.stdin.readline()
        return True
    return False


def record(client: RigClient, spec: dict, out_dir: Path, *, progress: Callable[[str], None],
           timeout_s: float | None = None, manual: Callable[[], bool] = _enter_pressed) -> list[Path]:
    """Arm, follow, download: the paths of the takes saved. RigApiError for a refused spec (422 with the
    reason), RecordFailed when no take was written; KeyboardInterrupt stops the recording, then saves what
    it took and raises again with the paths in its args."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = client.arm_recording(spec)
    rid = rec.id
    start = rec.spec.start
    waiting_for = trigger_from_json(start.model_dump(exclude_none=True), "start", start=True).describe()
    progress(f"recording {rid} armed: waiting for {waiting_for}"
             + (" (press Enter to start)" if start.on == "manual" else ""))
    saved: list[Path] = []
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    shown = ""
    try:
        while True:
            rec = client.recording(rid)
            saved += _save_new(client, rec, out_dir, saved, progress)
            if rec.state not in ("armed", "recording") and rec.writing == 0:
                break
            if manual():
                try:
                    client.trigger_recording(rid)
                    progress("manual trigger sent")
                except Exception as exc:  # noqa: BLE001 - the API's reason, shown; recording goes on
                    progress(f"no manual trigger: {exc}")
            if rec.state == "recording":
                line = f"take {rec.takes_done + 1}/{rec.spec.repeat}: {rec.take_s:.2f} s recorded ({rec.take_ticks} ticks)"
            elif rec.state == "armed":
                full = rec.buffered_s >= rec.spec.pre_s
                line = (f"armed, {rec.takes_done}/{rec.spec.repeat} takes; pre-trigger buffer "
                        + ("full" if full else f"filling (to {rec.spec.pre_s:g} s)"))
            else:
                line = f"{rec.state}, {rec.takes_done}/{rec.spec.repeat} takes"
            if line != shown:
                progress(line)
                shown = line
            if deadline is not None and time.monotonic() > deadline:
                progress(f"--timeout {timeout_s:g} s reached: stopping")
                _stop_and_wait(client, rid)
                rec = client.recording(rid)
                saved += _save_new(client, rec, out_dir, saved, progress)
                break
            time.sleep(POLL_S)
    except KeyboardInterrupt:
        progress("interrupted: stopping the recording and saving what it took")
        _stop_and_wait(client, rid)
        saved += _save_new(client, client.recording(rid), out_dir, saved, progress)
        raise KeyboardInterrupt(saved) from None
    failed = [t for t in rec.takes if t.state == "failed"]
    for t in failed:
        progress(f"take {t.take} not written: {t.error}")
    if not saved:
        raise RecordFailed(f"recording {rid} {rec.state} with no take written" + (f": {rec.error}" if rec.error else ""))
    return saved


def _stop_and_wait(client: RigClient, rid: int) -> None:
    from api.rest_client import RigApiError

    try:
        client.stop_recording(rid)
    except RigApiError as exc:
        if exc.status != 409:  # 409: it had just ended by itself
            raise
    for _ in range(240):
        if client.recording(rid).writing == 0:
            return
        time.sleep(POLL_S)


def _save_new(client: RigClient, rec, out_dir: Path, saved: list[Path], progress) -> list[Path]:
    names = {p.name for p in saved}
    new = []
    for t in rec.takes:
        if t.state == "written" and t.file not in names:
            path = client.download_recording(rec.id, out_dir / t.file, take=t.take)
            progress(f"take {t.take}: {t.ticks} ticks, {t.duration_s:.2f} s, {t.bytes} bytes"
                     + (f", cut ({t.cut})" if t.cut else "") + (f", {t.gaps} gaps" if t.gaps else "") + f" -> {path}")
            new.append(path)
    return new

