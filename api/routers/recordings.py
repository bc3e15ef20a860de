"""Recordings of the live loop as ASAM MDF 4 files (api.recordings.RecordingHub).

POST /recordings arms one with a trigger spec (422 with the reason for a spec that cannot be armed);
GET /recordings lists them with state and size, GET /recordings/{id} one of them (a take's progress);
POST /recordings/{id}/trigger fires its manual trigger, POST /recordings/{id}/stop ends it now (the take
running is written with what it has); GET /recordings/{id}/file?take=N downloads a written take (409
while it is not written yet); DELETE /recordings/{id} removes it and its files (409 while it is live).
"""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query
from fastapi.responses import FileResponse

from api.deps import WRITE, WRITE_JSON, RecordingsDep
from api.routers._responses import errors
from api.schemas import RecordingIn, RecordingOut, RecordingsOut

router = APIRouter(tags=["recordings"])
RecordingId = Annotated[int, Path(ge=1, le=2**31 - 1, description="the recording's id")]
E404 = "not_found: no recording with that id"


@router.post("/recordings", response_model=RecordingOut, status_code=201, dependencies=WRITE_JSON,
             responses=errors(400, 401, 409, 413, 415, 422, 502, 503,
                              e409="conflict: too many recordings live or listed, or the recordings quota is used up",
                              e422="validation: a spec that cannot be armed (the message names the field: an"
                                   " unknown channel or fault, negative times, pre_s beyond the buffer, ...)",
                              e503="unavailable: no controller answered (its tick rate is needed)"),
             summary="Arm a recording", operation_id="arm_recording")
async def arm_recording(body: RecordingIn, recordings: RecordingsDep) -> dict:
    """Arms a recording of every control tick: it waits for its start trigger, keeps pre_s before it from
    the pre-trigger buffer, and writes each take as an .mf4 once it ends."""
    return await recordings.arm(body.to_spec())


@router.get("/recordings", response_model=RecordingsOut, summary="The recordings, with state and size",
            operation_id="list_recordings")
async def list_recordings(recordings: RecordingsDep) -> dict:
    return {"recordings": recordings.list(), "used_bytes": recordings.used_bytes(),
            "quota_bytes": recordings.quota_bytes, "telemetry_dropped": recordings.counts["dropped"]}


@router.get("/recordings/{recording_id}", response_model=RecordingOut, responses=errors(404, 422, e404=E404),
            summary="One recording", operation_id="get_recording")
async def get_recording(recording_id: RecordingId, recordings: RecordingsDep) -> dict:
    return recordings.get(recording_id)


@router.post("/recordings/{recording_id}/trigger", response_model=RecordingOut, dependencies=WRITE,
             responses=errors(401, 404, 409, 422, e404=E404,
                              e409="conflict: it waits for no manual trigger (not live, or its trigger is another)"),
             summary="Fire a recording's manual trigger", operation_id="trigger_recording")
async def trigger_recording(recording_id: RecordingId, recordings: RecordingsDep) -> dict:
    """The manual start (armed with start on manual) or stop (recording with stop on manual) fires at the
    first tick after the newest one the recorder has."""
    return recordings.trigger(recording_id)


@router.post("/recordings/{recording_id}/stop", response_model=RecordingOut, dependencies=WRITE,
             responses=errors(401, 404, 409, 422, e404=E404, e409="conflict: it is not live (done, stopped, failed)"),
             summary="Stop a recording now", operation_id="stop_recording")
async def stop_recording(recording_id: RecordingId, recordings: RecordingsDep) -> dict:
    """Ends it: a take running is written with what it has (cut "stopped"); no more takes are taken."""
    return recordings.stop(recording_id)


@router.get("/recordings/{recording_id}/file", response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}}, "description": "the take's .mf4"},
                       **errors(404, 409, 422, e404="not_found: no such recording or take",
                                e409="conflict: the take is not written yet (the recording is running), or failed")},
            summary="Download a take's MDF 4 file", operation_id="download_recording")
async def download_recording(recording_id: RecordingId, recordings: RecordingsDep,
                             take: Annotated[int, Query(ge=1, le=1000, description="the take (default 1)")] = 1):
    path = recordings.file_of(recording_id, take)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.delete("/recordings/{recording_id}", status_code=204, dependencies=WRITE,
               responses=errors(401, 404, 409, 422, e404=E404, e409="conflict: it is live or a take is being written"),
               summary="Delete a recording and its files", operation_id="delete_recording")
async def delete_recording(recording_id: RecordingId, recordings: RecordingsDep) -> None:
    recordings.delete(recording_id)
