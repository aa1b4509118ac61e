"""One router per resource, gathered into ``api_router`` (mounted under ``/api/v1``)."""

from fastapi import APIRouter

from server.api.routes import (
    audit,
    auth,
    calibrations,
    health,
    identifications,
    live,
    live_control,
    profiles,
    session_identification,
    sessions,
    setups,
    station,
    subjects,
    users,
)

api_router = APIRouter()
for module in (
    health,
    auth,
    users,
    subjects,
    setups,
    calibrations,
    identifications,
    profiles,
    sessions,
    session_identification,
    live_control,
    station,
    live,
    audit,
):
    api_router.include_router(module.router)
