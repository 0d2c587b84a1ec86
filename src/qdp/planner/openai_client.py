"""The VLM backend for any OpenAI-compatible chat server (OpenAI, vLLM, llama.cpp, ...)."""

from __future__ import annotations

import base64
import os
import time

from qdp.planner.vlm import VlmError, VlmRequest


class OpenAIClient:
    """Chat completions against any OpenAI-compatible server (OpenAI, vLLM, llama.cpp, ...).

    Model, base URL and key come from the arguments or from ``QDP_VLM_MODEL``,
    ``QDP_VLM_BASE_URL`` and ``OPENAI_API_KEY``. Images go as base64 PNG data URLs.
    Time-outs, connection errors, 429 and 5xx answers are retried with exponential back-off
    (``backoff * 2**k`` s, at most ``max_backoff``); other 4xx errors are not.

    Args:
        model: model name (default ``gpt-4o``).
        base_url: server root including ``/v1`` (default: OpenAI's).
        api_key: key; a local server without auth takes any string (``"EMPTY"`` is used).
        timeout: seconds per request.
        max_retries: retries after the first try.
        backoff, max_backoff: seconds.
        temperature: sampling temperature (0 for reproducibility).
        json_mode: ask for ``response_format={"type": "json_object"}``.
        sleep: the sleep function (tests pass a fake).
    """

    def __init__(self, model: str | None = None, base_url: str | None = None, api_key: str | None = None,
                 timeout: float = 60.0, max_retries: int = 3, backoff: float = 1.0, max_backoff: float = 30.0,
                 temperature: float = 0.0, json_mode: bool = True, max_tokens: int = 1024, sleep=time.sleep):
        try:
            import openai
        except ImportError:
            raise RuntimeError("the OpenAI client needs the `openai` package (a qdp dependency): pip install openai") from None
        self.model = model or os.environ.get("QDP_VLM_MODEL") or "gpt-4o"
        self.base_url = base_url or os.environ.get("QDP_VLM_BASE_URL") or None
        key = api_key or os.environ.get("OPENAI_API_KEY")
        if key is None:
            if self.base_url is None:
                raise ValueError(
                    "no API key: set OPENAI_API_KEY (or pass api_key), or point QDP_VLM_BASE_URL / "
                    "--base-url at a local OpenAI-compatible server")
            key = "EMPTY"
        if timeout <= 0 or max_retries < 0:
            raise ValueError(f"timeout must be > 0 and max_retries >= 0, got {timeout}, {max_retries}")
        self.timeout, self.max_retries = float(timeout), int(max_retries)
        self.backoff, self.max_backoff = float(backoff), float(max_backoff)
        self.temperature, self.json_mode, self.max_tokens = temperature, json_mode, max_tokens
        self._sleep = sleep
        self._openai = openai
        self._client = openai.OpenAI(api_key=key, base_url=self.base_url, timeout=self.timeout, max_retries=0)
        self.name = f"openai:{self.model}@{self.base_url or 'api.openai.com'}"
        self.calls = 0

    @staticmethod
    def to_messages(request: VlmRequest) -> list[dict]:
        out = []
        for m in request.messages:
            if not m.images:
                out.append({"role": m.role, "content": m.text})
                continue
            content = [{"type": "text", "text": m.text}]
            for img in m.images:
                url = "data:image/png;base64," + base64.b64encode(img).decode("ascii")
                content.append({"type": "image_url", "image_url": {"url": url}})
            out.append({"role": m.role, "content": content})
        return out

    def complete(self, request: VlmRequest) -> str:
        o = self._openai
        kw = dict(model=self.model, messages=self.to_messages(request), temperature=self.temperature,
                  max_tokens=self.max_tokens)
        if self.json_mode:
            kw["response_format"] = {"type": "json_object"}
        last: Exception | None = None
        for attempt in range(self.max_retries + 1):
            if attempt:
                self._sleep(min(self.backoff * 2 ** (attempt - 1), self.max_backoff))
            self.calls += 1
            try:
                r = self._client.chat.completions.create(**kw)
            except (o.APITimeoutError, o.APIConnectionError, o.RateLimitError, o.InternalServerError) as e:
                last = e
                continue
            except o.APIStatusError as e:
                if e.status_code >= 500:
                    last = e
                    continue
                raise VlmError(f"{self.name} refused the request (HTTP {e.status_code}): {e.message}") from None
            if not r.choices:
                raise VlmError(f"{self.name} returned no choices")
            return r.choices[0].message.content or ""
        raise VlmError(f"{self.name} failed after {self.max_retries + 1} tries: {type(last).__name__}: {last}")
