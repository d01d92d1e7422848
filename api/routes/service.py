"""The service itself: health and what it offers."""
from __future__ import annotations

from fastapi import APIRouter, Depends

from api.deps import get_settings
from api.schemas import Health
from api.settings import Settings
from api.tasks import KINDS

router = APIRouter(tags=["service"])


@router.get("/health", response_model=Health, summary="The service answers")
def health(settings: Settings = Depends(get_settings)) -> Health:
    return Health(status="ok", queue="redis" if settings.redis_url else "sqlite",
                  job_kinds=sorted(KINDS), auth=settings.auth_enabled)
