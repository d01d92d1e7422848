"""Schemathesis against our own OpenAPI document, with authentication on: generated requests
for every operation get answers that conform to the documented status codes, content types,
headers and response schemas; never a 5xx; a request without the token is refused.

Rig motion is left out (a schema-valid turntable target of 1e300° is a real, endless move;
tests/test_api_rig.py covers motion and the stop), and so is starting a scan session (a real
scan of minutes in the background; tests/test_api_sessions.py covers sessions)."""
from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis is not installed")
from hypothesis import HealthCheck, settings as hsettings  # noqa: E402
from schemathesis.specs.openapi.checks import positive_data_acceptance  # noqa: E402

from api.app import create_app  # noqa: E402
from api_fixtures import settings  # noqa: E402

TOKEN = "schema-test-token"
# Schemathesis reads the schema when the module is collected; the app over a throwaway dir.
_DATA = Path(tempfile.mkdtemp(prefix="scanrig-schema-")) / "data"
atexit.register(shutil.rmtree, _DATA.parent, True)
schema = schemathesis.openapi.from_asgi(
    "/api/v1/openapi.json",
    create_app(settings(_DATA, max_upload_bytes=4096, host="0.0.0.0", tokens={"fuzzer": TOKEN})))

# Operations whose bodies hold more than their schema can say (a PLY file, a skeleton document,
# an animation file, artefact ids that must exist): a schema-valid body may rightly get a 422 there.
CONTENT_CHECKED = {("POST", "/api/v1/clouds"), ("POST", "/api/v1/skeletons"), ("POST", "/api/v1/animations"),
                   ("POST", "/api/v1/jobs")}


@schema.exclude(path_regex=r"/rig/(move|home|stop|reset)$").exclude(method="POST", path_regex=r"/sessions$").parametrize()
@hsettings(max_examples=5, deadline=None, suppress_health_check=list(HealthCheck))
def test_every_operation_answers_as_documented(case):
    excluded = [positive_data_acceptance] if (case.method, case.path) in CONTENT_CHECKED else []
    case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"}, excluded_checks=excluded)
