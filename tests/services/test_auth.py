"""Optional bearer-token auth: on when CBF_AUTH_TOKEN is set, health endpoints stay open; CORS is off."""

import httpx
import numpy as np

from cbfocus import wire
from services.common.settings import StackSettings
from services.launch import Stack
from tests.stack import free_ports


def test_bearer_token(tmp_path, monkeypatch):
    monkeypatch.setenv("CBF_RELATIONS_PORT", str(free_ports(1)[0]))
    monkeypatch.setenv("CBF_AUTH_TOKEN", "s3cret")
    st = Stack(StackSettings(), with_redis=False, log=open(tmp_path / "log", "w"))
    st.start_service("relations")
    try:
        url = st.s.url("relations")
        body = wire.dumps_json({"objects": [{"name": "cube", "points": np.zeros((4, 3), np.float32)}]})
        h = {"Content-Type": "application/json"}
        r = httpx.post(url + "/relations", content=body, headers=h)
        assert r.status_code == 401 and r.json()["field"] == "Authorization"
        for wrong in ("Bearer wrong", "Bearer s3cre", "Bearer s3cret2", "s3cret", "Bearer s3crét"):
            r = httpx.post(url + "/relations", content=body, headers={**h, "Authorization": wrong.encode()})
            assert r.status_code == 401, wrong
        assert httpx.get(url + "/any-path-a-scanner-tries").status_code == 401
        metrics = httpx.get(url + "/metrics").text   # refused requests mint no series of their own paths
        assert 'route="unauthorized"' in metrics and "any-path-a-scanner-tries" not in metrics
        r = httpx.post(url + "/relations", content=body, headers={**h, "Authorization": "Bearer s3cret"})
        assert r.status_code == 200 and r.json()["backend"] == "geometric"
        assert httpx.get(url + "/healthz").status_code == 200 and httpx.get(url + "/readyz").status_code == 200
        # CORS is off: no origin is allowed, so a browser page elsewhere cannot read any answer
        origin = {"Origin": "http://elsewhere.example"}
        for resp in (httpx.get(url + "/healthz", headers=origin),
                     httpx.post(url + "/relations", content=body, headers={**h, **origin, "Authorization": "Bearer s3cret"}),
                     httpx.options(url + "/relations", headers={**origin, "Access-Control-Request-Method": "POST"})):
            assert not any(k.lower().startswith("access-control-allow") for k in resp.headers), resp.headers
    finally:
        st.stop()
