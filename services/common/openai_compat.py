"""A minimal client for OpenAI-compatible chat completions with JSON-schema output."""

from __future__ import annotations

import json
from typing import Any

import httpx


def image_part(rgb) -> list[dict]:
    """An (H, W, 3) uint8 RGB image as a chat message part (PNG data URL); none when absent."""
    if rgb is None:
        return []
    import base64

    import cv2
    import numpy as np

    ok, png = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        return []
    return [{"type": "image_url", "image_url": {"url": "data:image/png;base64," + base64.b64encode(png.tobytes()).decode()}}]


class LLMError(RuntimeError):
    """Timeout, HTTP failure or an answer that is not the demanded JSON."""


class ChatJSON:
    def __init__(self, base_url: str, model: str, api_key: str | None, timeout_s: float) -> None:
        if not base_url or not model:
            raise ValueError("an OpenAI-compatible backend needs a base URL and a model name")
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model = model
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.client = httpx.Client(timeout=timeout_s, headers=headers)

    def ask(self, content: list[dict] | str, schema_name: str, schema: dict) -> Any:
        body = {"model": self.model, "temperature": 0,
                "messages": [{"role": "user", "content": content}],
                "response_format": {"type": "json_schema",
                                    "json_schema": {"name": schema_name, "strict": True, "schema": schema}}}
        try:
            r = self.client.post(self.url, json=body)
            r.raise_for_status()
            text = r.json()["choices"][0]["message"]["content"]
            return json.loads(text)
        except httpx.TimeoutException:
            raise LLMError("timed out") from None
        except httpx.HTTPError as exc:
            raise LLMError(f"request failed: {exc}") from None
        except (ValueError, KeyError, IndexError, TypeError) as exc:
            raise LLMError(f"answer is not valid JSON: {exc}") from None
