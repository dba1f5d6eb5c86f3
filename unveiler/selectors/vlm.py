"""The ``vlm`` selector: the paper's GPT-4o baseline, as a client of any OpenAI-compatible
chat-completions endpoint (extra ``unveiler[vlm]``: httpx).

Each decision sends one user message with two images and a question:

1. the top-down view (colour when the observation has it, else heights as grey), enlarged
   ``scale`` times, every visible object outlined and numbered 0..N-1 at its centroid (the
   numbers are the observation's object indices) and a red circle where the target is thought
   to be (``target_prior_px``);
2. the target reference (a top-down depth view of the target alone), at the same scale;
3. the question (:data:`QUESTION`): which object to remove next, the target itself if it can be
   grasped, answered as the JSON object ``{"object": <int>, "reason": "<text>"}``.

The answer must parse against that schema (a JSON object, one integer ``object`` in [0, N), an
optional string ``reason``, nothing else; a single ```json fence around it is accepted). Timeouts,
transport errors, HTTP 408/409/429/5xx, refusals (``message.refusal`` or ``finish_reason``
``content_filter``), malformed and out-of-range answers are retried, at most ``max_retries``
times, with exponential backoff from ``retry_backoff_s``; other HTTP errors (400, 401, 403, 404)
are not retried. When no attempt gives a valid answer, the ``fallback`` selector decides and the
record says so: ``info["fallback"] = {"reason", "selector"}``. Every attempt's outcome,
latency and token counts (``usage``) go into ``info["attempts"]``, with totals beside them.

Structured output: the HTTP client asks for the schema as ``response_format``
(``{"type": "json_schema", ...}``, :data:`ANSWER_SCHEMA`). An endpoint that rejects it (HTTP 400
whose body names ``response_format``) is asked again at once in plain JSON mode
(``{"type": "json_object"}``), then without ``response_format``; the client remembers what its
endpoint accepted, so later decisions start there (``info["response_format"]``, and
``info["response_format_rejected"]`` lists what the endpoint refused). A model that still wraps
its JSON in prose (``Sure! The answer is {"object": 2} because ...``) is accepted when the text
holds exactly one JSON object of the schema (equal repeats count once); the attempt's
``parsed`` says how the answer was read: ``"json"`` (the whole text), ``"fenced"`` (one
```json fence) or ``"embedded"`` (found in prose). Two different objects of the schema, or
none, are ``malformed`` and retried.

The API key comes from ``api_key`` or the ``UNVEILER_VLM_API_KEY`` / ``OPENAI_API_KEY``
environment variables. It is sent only as ``Authorization: Bearer``; it is not kept in
``info``, in error messages or in the selector's ``repr``.

``client="stub"`` is a deterministic offline client for tests and demos: it answers through
the same schema and parser with the proximity rule (the target when it is visible and nothing
is near it, else the object nearest it or its prior). Its numbers are the proximity
selector's, not a VLM's; reports label it as the stub.
"""

from __future__ import annotations

import base64
import json
import os
import re
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np

from unveiler.core.options import mask_secrets
from unveiler.core.registry import make_selector, register_selector
from unveiler.core.types import Observation, Selection
from unveiler.core.validation import OptionError, integer, non_negative_number, one_of, positive_number
from unveiler.perception.masks import mask_centroids
from unveiler.selectors.common import one_hot

KEY_VARIABLES = ("UNVEILER_VLM_API_KEY", "OPENAI_API_KEY")
INSTALL_HINT = "pip install 'unveiler[vlm]'"
RETRYABLE_STATUS = frozenset({408, 409, 429, 500, 502, 503, 504})
RESPONSE_FORMATS = ("json_schema", "json_object", "none")
"""What the HTTP client asks for, best first: each is tried after the endpoint rejects the one before."""
ANSWER_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {"object": {"type": "integer", "description": "the number of the object to remove next"}, "reason": {"type": "string"}},
    "required": ["object", "reason"],
    "additionalProperties": False,
}
"""The JSON schema of an answer (``reason`` is optional for the parser, required of the model)."""
QUESTION = (
    "You are planning for a robot that must retrieve a target object from a cluttered table. "
    "Image 1 is a top-down view of the table; every visible object is outlined and numbered 0 to {last}. "
    "The red circle marks where the target is thought to be; the target may be partly or entirely hidden under other objects. "
    "Image 2 is a top-down depth view of the target alone (brighter is taller). "
    "The robot removes one object per step with a parallel-jaw push-grasp. "
    "Which object should it remove next? If the target itself is visible and can be grasped now, answer with the target's number. "
    'Answer with only a JSON object: {{"object": <number>, "reason": "<one sentence>"}}.'
)


class VLMError(RuntimeError):
    """The vlm selector cannot be built or used (missing dependency, bad configuration)."""


@dataclass(frozen=True)
class ChatReply:
    """What one chat-completions call returned: the message text (None when absent), a
    refusal text, the finish reason and the token counts (None when not reported)."""

    content: str | None
    refusal: str | None = None
    finish_reason: str | None = None
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    response_format: str | None = None  # the one of RESPONSE_FORMATS the request used; None: not an HTTP reply


def response_format_field(mode: str) -> dict[str, Any] | None:
    """The request's ``response_format`` for one of :data:`RESPONSE_FORMATS` (None: leave it out)."""
    if mode == "json_schema":
        return {"type": "json_schema", "json_schema": {"name": "next_removal", "strict": True, "schema": ANSWER_SCHEMA}}
    if mode == "json_object":
        return {"type": "json_object"}
    return None


class AttemptFailed(Exception):
    """One attempt gave no usable reply. ``outcome`` names why (``timeout``, ``http_503``,
    ``transport``, ``refusal``, ``malformed``, ``out_of_range``); ``retryable`` says whether
    another attempt may help. The message never contains the API key."""

    def __init__(self, outcome: str, detail: str, retryable: bool = True, reply: ChatReply | None = None) -> None:
        super().__init__(f"{outcome}: {detail}")
        self.outcome, self.detail, self.retryable, self.reply = outcome, detail, retryable, reply


class ChatClient(Protocol):
    """One chat-completions call. ``obs`` is there for offline clients (the stub); an HTTP
    client sends only ``messages``."""

    def complete(self, messages: list[dict[str, Any]], obs: Observation) -> ChatReply: ...


class HTTPChatClient:
    """POST ``{base_url}/chat/completions`` with httpx (the OpenAI wire format, which vLLM,
    Ollama, LM Studio, llama.cpp's server and the hosted APIs all speak)."""

    def __init__(
        self, base_url: str, model: str, api_key: str | None, timeout: float, max_tokens: int = 200, response_format: str = RESPONSE_FORMATS[0]
    ) -> None:
        try:
            import httpx
        except ImportError as exc:
            raise VLMError(f"the vlm selector's HTTP client needs httpx: {INSTALL_HINT}") from exc
        self._httpx = httpx
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model, self.max_tokens = model, int(max_tokens)
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._client = httpx.Client(timeout=timeout, headers=headers)
        if response_format not in RESPONSE_FORMATS:
            raise ValueError(f"response_format must be one of {list(RESPONSE_FORMATS)}, got {response_format!r}")
        self.response_format = response_format  # what this endpoint is asked for now (module docstring)
        self.rejected_formats: list[str] = []  # what it refused, in order
        self._key = api_key

    def __repr__(self) -> str:
        return f"HTTPChatClient(url={self.url!r}, model={self.model!r})"

    def _scrub(self, text: str) -> str:
        """``text`` with the key masked: an error page may echo the request's headers."""
        return text.replace(self._key, "***") if self._key else text

    def complete(self, messages: list[dict[str, Any]], obs: Observation) -> ChatReply:
        httpx = self._httpx
        body = {"model": self.model, "messages": messages, "temperature": 0, "max_tokens": self.max_tokens}
        try:
            response = self._post(body)
        except httpx.TimeoutException as exc:
            raise AttemptFailed("timeout", type(exc).__name__) from None
        except httpx.HTTPError as exc:
            raise AttemptFailed("transport", type(exc).__name__) from None
        if response.status_code >= 400:
            raise AttemptFailed(f"http_{response.status_code}", self._scrub(response.text[:200]), retryable=response.status_code in RETRYABLE_STATUS)
        try:
            data = response.json()
            choice = data["choices"][0]
            message = choice.get("message") or {}
            usage = data.get("usage") or {}
        except (ValueError, KeyError, IndexError, TypeError, AttributeError):
            raise AttemptFailed("malformed", "the response is not a chat completion") from None
        return ChatReply(
            message.get("content"),
            message.get("refusal"),
            choice.get("finish_reason"),
            usage.get("prompt_tokens"),
            usage.get("completion_tokens"),
            self.response_format,
        )

    def _post(self, body: dict[str, Any]) -> Any:
        """POST ``body`` with the best ``response_format`` the endpoint has not rejected; a 400
        that names ``response_format`` moves to the next of :data:`RESPONSE_FORMATS` (kept for
        later calls) and sends again at once. Returns the httpx response."""
        while True:
            requested = response_format_field(self.response_format)
            response = self._client.post(self.url, json=body if requested is None else {**body, "response_format": requested})
            if not (response.status_code == 400 and requested is not None and "response_format" in response.text):
                return response
            self.rejected_formats.append(self.response_format)
            self.response_format = RESPONSE_FORMATS[RESPONSE_FORMATS.index(self.response_format) + 1]


class StubChatClient:
    """Deterministic offline answers with the proximity rule (module docstring), written as
    the JSON a VLM is asked for, so that the parser and the records run as with a real one."""

    def __init__(self) -> None:
        self._rule = make_selector("proximity")

    def complete(self, messages: list[dict[str, Any]], obs: Observation) -> ChatReply:
        sel = self._rule.select(obs)
        return ChatReply(
            json.dumps({"object": int(sel.index), "reason": f"stub: proximity rule ({sel.info.get('rule')})"}),
            finish_reason="stop",
            prompt_tokens=0,
            completion_tokens=0,
        )


def _png_data_url(image: np.ndarray) -> str:
    ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise VLMError("could not encode an image as PNG")
    return "data:image/png;base64," + base64.b64encode(png.tobytes()).decode("ascii")


def _grey(heights: np.ndarray, max_height: float) -> np.ndarray:
    grey = np.rint(np.clip(np.asarray(heights, np.float32) / max_height, 0, 1) * 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


def numbered_scene_image(obs: Observation, scale: int = 4, max_height: float = 0.30) -> np.ndarray:
    """(H * scale, W * scale, 3) uint8 RGB: the top-down view with each object outlined and
    numbered at its centroid (the observation's indices) and a red circle at the target prior."""
    base = obs.color if obs.color is not None else _grey(obs.heightmap, max_height)
    image = cv2.resize(base, (obs.shape[1] * scale, obs.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    for mask in obs.masks:
        big = cv2.resize(mask.astype(np.uint8), (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(big, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(image, contours, -1, (255, 255, 0), 1)
    r, c = obs.target_prior_px
    cv2.circle(image, (int(round((c + 0.5) * scale)), int(round((r + 0.5) * scale))), 6 * scale, (255, 0, 0), 2)
    for i, (row, col) in enumerate(mask_centroids(obs.masks)):
        text, font, size = str(i), cv2.FONT_HERSHEY_SIMPLEX, 0.45
        (w, h), _ = cv2.getTextSize(text, font, size, 1)
        at = (int((col + 0.5) * scale - w / 2), int((row + 0.5) * scale + h / 2))
        cv2.putText(image, text, at, font, size, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(image, text, at, font, size, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def reference_image(obs: Observation, scale: int = 4, max_height: float = 0.30) -> np.ndarray:
    """The target reference as an enlarged grey depth image, (h * scale, w * scale, 3) uint8."""
    ref = _grey(obs.target_reference, max_height)
    return cv2.resize(ref, (ref.shape[1] * scale, ref.shape[0] * scale), interpolation=cv2.INTER_NEAREST)


def build_messages(obs: Observation, scale: int = 4, max_height: float = 0.30) -> list[dict[str, Any]]:
    """The chat messages of one decision (module docstring), images as PNG data URLs."""
    content = [
        {"type": "image_url", "image_url": {"url": _png_data_url(numbered_scene_image(obs, scale, max_height))}},
        {"type": "image_url", "image_url": {"url": _png_data_url(reference_image(obs, scale, max_height))}},
        {"type": "text", "text": QUESTION.format(last=obs.n_objects - 1)},
    ]
    return [{"role": "user", "content": content}]


_FENCE = re.compile(r"^```(?:json)?\s*(.*?)\s*```$", re.DOTALL)


def _of_schema(answer: Any) -> bool:
    """True when ``answer`` is ``{"object": int, "reason": str?}`` and nothing else (range not checked)."""
    if not isinstance(answer, dict) or "object" not in answer or set(answer) - {"object", "reason"}:
        return False
    index, reason = answer["object"], answer.get("reason", "")
    return not isinstance(index, bool) and isinstance(index, int) and isinstance(reason, str)


def embedded_answers(text: str) -> list[dict[str, Any]]:
    """The distinct JSON objects of the answer schema in ``text`` (prose around them), in order
    of appearance; an object nested in another JSON value is not counted on its own."""
    decoder = json.JSONDecoder()
    found: list[dict[str, Any]] = []
    at = text.find("{")
    while at >= 0:
        try:
            value, end = decoder.raw_decode(text, at)
        except json.JSONDecodeError:
            at = text.find("{", at + 1)
            continue
        if _of_schema(value) and value not in found:
            found.append(value)
        at = text.find("{", end)
    return found


def parse_reply(reply: ChatReply, n_objects: int) -> tuple[int, str]:
    """The object index of a reply, against the schema ``{"object": int, "reason": str?}``, and
    how it was read: ``"json"`` (the whole text), ``"fenced"`` (one ```json fence) or
    ``"embedded"`` (exactly one object of the schema in prose; module docstring). Anything else
    raises :class:`AttemptFailed` (``refusal``, ``malformed``, ``out_of_range``)."""
    if reply.refusal or reply.finish_reason == "content_filter":
        raise AttemptFailed("refusal", (reply.refusal or "content filter")[:200], reply=reply)
    if not isinstance(reply.content, str) or not reply.content.strip():
        raise AttemptFailed("malformed", "empty answer", reply=reply)
    text = reply.content.strip()
    fenced = _FENCE.match(text)
    text, parsed = (fenced.group(1), "fenced") if fenced else (text, "json")
    try:
        answer = json.loads(text)
    except json.JSONDecodeError:
        candidates = embedded_answers(text)
        if len(candidates) != 1:
            what = "no JSON object of the schema" if not candidates else f"{len(candidates)} different JSON objects of the schema"
            raise AttemptFailed("malformed", f"not JSON, and {what} in it: {text[:80]!r}", reply=reply) from None
        answer, parsed = candidates[0], "embedded"
    if not isinstance(answer, dict) or "object" not in answer or set(answer) - {"object", "reason"}:
        raise AttemptFailed("malformed", f"expected {{'object': int, 'reason': str}}, got {text[:80]!r}", reply=reply)
    if not _of_schema(answer):
        raise AttemptFailed("malformed", f"'object' must be an integer and 'reason' a string, got {text[:80]!r}", reply=reply)
    index = answer["object"]
    if not 0 <= index < n_objects:
        raise AttemptFailed("out_of_range", f"object {index} is not one of 0..{n_objects - 1}", reply=reply)
    return index, parsed


def parse_answer(reply: ChatReply, n_objects: int) -> int:
    """The object index of a reply (:func:`parse_reply` without how it was read)."""
    return parse_reply(reply, n_objects)[0]


@dataclass
class _Tally:
    """The attempts of one decision; ``secrets`` (the configured API keys) are masked in every
    detail before it is kept (an endpoint's reply, a 200 one too, may echo the request's headers)."""

    attempts: list[dict[str, Any]] = field(default_factory=list)
    secrets: tuple[str, ...] = ()

    def add(self, outcome: str, latency: float, reply: ChatReply | None, detail: str = "", parsed: str | None = None) -> None:
        entry: dict[str, Any] = {"outcome": outcome, "latency_s": round(latency, 4)}
        if reply is not None:
            entry.update(prompt_tokens=reply.prompt_tokens, completion_tokens=reply.completion_tokens)
            if reply.response_format is not None:
                entry["response_format"] = reply.response_format
        if parsed is not None:
            entry["parsed"] = parsed
        if detail:
            entry["detail"] = mask_secrets(detail, self.secrets)[:200]
        self.attempts.append(entry)

    def totals(self) -> dict[str, Any]:
        tokens = lambda key: sum(a.get(key) or 0 for a in self.attempts)  # noqa: E731
        return {
            "latency_s": round(sum(a["latency_s"] for a in self.attempts), 4),
            "prompt_tokens": tokens("prompt_tokens"),
            "completion_tokens": tokens("completion_tokens"),
        }


@register_selector("vlm")
class VLMSelector:
    """A VLM asked which object to remove (module docstring).

    ``api_key`` is declared secret (:attr:`secret_options`): policy labels, paths, records and
    reports show it as ``***``, and every stored reply detail has it masked.

    Args:
        base_url: the endpoint's base, e.g. ``http://127.0.0.1:8000/v1`` (``/chat/completions``
            is appended); required unless ``client="stub"``.
        model: the model name the endpoint serves, e.g. ``gpt-4o``.
        api_key: the bearer token; None reads ``UNVEILER_VLM_API_KEY``, then ``OPENAI_API_KEY``
            (a local server may need none).
        timeout: seconds per request.
        max_retries: further attempts after a failed one (0: a single attempt).
        retry_backoff_s: seconds before the first retry, doubled before each next one.
        fallback: the selector that decides when no attempt gives a valid answer.
        client: ``"http"`` or ``"stub"`` (offline, deterministic; module docstring), or any
            object with the :class:`ChatClient` method.
        scale: image enlargement factor (the 100 x 100 heightmap becomes 400 x 400).
        max_height: metres drawn as white in the grey depth images.
        response_format: the structured output the HTTP client asks for first, one of
            :data:`RESPONSE_FORMATS` (``"json_schema"``; an endpoint that rejects it is asked for
            the next one; ``"none"`` never sends ``response_format``).
    """

    secret_options = ("api_key",)
    """Options redacted wherever the policy is named (read by the registry)."""

    def __init__(
        self,
        base_url: str | None = None,
        model: str | None = None,
        api_key: str | None = None,
        timeout: float = 30.0,
        max_retries: int = 2,
        retry_backoff_s: float = 1.0,
        fallback: str = "proximity",
        client: str | ChatClient = "http",
        scale: int = 4,
        max_height: float = 0.30,
        response_format: str = RESPONSE_FORMATS[0],
    ) -> None:
        timeout = positive_number("timeout (seconds)", timeout)
        self.max_retries = integer("max_retries", max_retries, minimum=0)
        self.retry_backoff_s = non_negative_number("retry_backoff_s (seconds)", retry_backoff_s)
        self.scale, self.max_height = integer("scale", scale, minimum=1), positive_number("max_height (metres)", max_height)
        response_format = one_of("response_format", response_format, RESPONSE_FORMATS)
        if not isinstance(fallback, str):
            raise OptionError(f"fallback must be a selector name, got {fallback!r} ({type(fallback).__name__})")
        for name, text in (("base_url", base_url), ("model", model)):
            if text is not None and not isinstance(text, str):
                raise OptionError(f"{name} must be text, got {text!r} ({type(text).__name__})")
        self.fallback_name = fallback
        self.fallback = make_selector(fallback)
        self._secrets = tuple(k for k in (api_key, *(os.environ.get(v) for v in KEY_VARIABLES)) if isinstance(k, str) and k)
        if client == "stub":
            self.client: ChatClient = StubChatClient()
            self.model = "stub"
        elif client == "http":
            if not base_url:
                raise VLMError(
                    "the vlm selector needs base_url (an OpenAI-compatible endpoint, e.g. http://127.0.0.1:8000/v1), or client='stub' for the offline stub"
                )
            if not model:
                raise VLMError("the vlm selector needs model (the name the endpoint serves, e.g. gpt-4o)")
            key = api_key or next((os.environ[v] for v in KEY_VARIABLES if os.environ.get(v)), None)
            self.client = HTTPChatClient(base_url, model, key, timeout, response_format=response_format)
            self.model = model
        elif isinstance(client, str):
            raise ValueError(f"client must be 'http', 'stub' or a ChatClient, got {client!r}")
        else:
            self.client, self.model = client, model or type(client).__name__

    def __repr__(self) -> str:
        return f"VLMSelector(client={self.client!r}, model={self.model!r}, max_retries={self.max_retries}, fallback={self.fallback_name!r})"

    def _format_info(self) -> dict[str, Any]:
        """``response_format`` (what the HTTP client asks its endpoint for now) and
        ``response_format_rejected`` (what the endpoint refused); empty for other clients."""
        if not isinstance(self.client, HTTPChatClient):
            return {}
        return {"response_format": self.client.response_format, "response_format_rejected": list(self.client.rejected_formats)}

    def select(self, obs: Observation) -> Selection:
        messages = build_messages(obs, self.scale, self.max_height)
        tally = _Tally(secrets=self._secrets)
        failure: AttemptFailed | None = None
        for attempt in range(self.max_retries + 1):
            if attempt and self.retry_backoff_s:
                time.sleep(self.retry_backoff_s * 2 ** (attempt - 1))
            start = time.perf_counter()
            reply = None
            try:
                reply = self.client.complete(messages, obs)
                index, parsed = parse_reply(reply, obs.n_objects)
            except AttemptFailed as exc:
                tally.add(exc.outcome, time.perf_counter() - start, exc.reply or reply, exc.detail)
                failure = exc
                if not exc.retryable:
                    break
                continue
            tally.add("ok", time.perf_counter() - start, reply, parsed=parsed)
            info = {"rule": "vlm", "model": self.model, "answer": index, "attempts": tally.attempts, "fallback": None, **tally.totals(), **self._format_info()}
            return Selection(probs=one_hot(obs.n_objects, index), index=index, info=info)
        chosen = self.fallback.select(obs)
        reason = failure.outcome if failure is not None else "no attempt"
        info = {
            "rule": "vlm",
            "model": self.model,
            "answer": None,
            "attempts": tally.attempts,
            "fallback": {"reason": reason, "selector": self.fallback_name},
            **tally.totals(),
            **self._format_info(),
        }
        return Selection(probs=chosen.probs, index=chosen.index, scores=chosen.scores, info=info)
