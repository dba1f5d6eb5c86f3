"""The VLM selector against a local HTTP server that imitates a chat-completions endpoint."""

import base64
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np
import pytest

pytest.importorskip("httpx")

from tests.fakes import observation_from_boxes, square  # noqa: E402
from unveiler import make_selector  # noqa: E402
from unveiler.core.records import to_jsonable  # noqa: E402
from unveiler.selectors.vlm import KEY_VARIABLES, ChatReply, VLMError, build_messages, numbered_scene_image, parse_answer  # noqa: E402

KEY = "sk-test-0123456789abcdef"
T, A, B, C = (50, 50), (50, 58), (50, 88), (38, 50)


def obs4():
    return observation_from_boxes([square(T), square(A), square(B), square(C)], target=0)


def completion(content=None, refusal=None, finish="stop"):
    return {
        "choices": [{"message": {"role": "assistant", "content": content, "refusal": refusal}, "finish_reason": finish}],
        "usage": {"prompt_tokens": 812, "completion_tokens": 9},
    }


class FakeEndpoint:
    """Serves scripted replies in order on 127.0.0.1: ("json", body), ("status", code),
    ("echo", None), a 400 whose body repeats the Authorization header, or ("hang", None), which
    holds the request until the test ends (the client's timeout fires). A request whose
    ``response_format`` type is in ``rejects`` gets a 400 naming response_format instead (the
    script is not advanced), as vLLM and older servers answer a format they do not support."""

    def __init__(self, script, rejects=()):
        self.script, self.requests, self.rejects = list(script), [], set(rejects)
        self.release = threading.Event()
        endpoint = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                endpoint.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
                requested = (body.get("response_format") or {}).get("type")
                if requested in endpoint.rejects:
                    kind, value = "rejected", f"response_format type {requested!r} is not supported by this model"
                else:
                    kind, value = endpoint.script.pop(0) if endpoint.script else ("status", 500)
                if kind == "hang":
                    endpoint.release.wait(10)
                    return
                if kind == "echo":
                    kind, value = "status", 400
                    payload = json.dumps({"error": f"bad request with {self.headers.get('Authorization')}"}).encode()
                elif kind == "rejected":
                    kind, value, payload = "status", 400, json.dumps({"error": {"message": value, "param": "response_format"}}).encode()
                else:
                    payload = json.dumps(value).encode() if kind == "json" else b'{"error": "scripted"}'
                self.send_response(200 if kind == "json" else value)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()
        self.base_url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    def close(self):
        self.release.set()
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def endpoint():
    made = []

    def make(*script, rejects=()):
        made.append(FakeEndpoint(script, rejects))
        return made[-1]

    yield make
    for e in made:
        e.close()


def vlm(url, **kw):
    return make_selector(
        "vlm", base_url=url, model="fake-4o", api_key=KEY, timeout=kw.pop("timeout", 5.0), max_retries=kw.pop("max_retries", 2), retry_backoff_s=0, **kw
    )


def test_a_valid_answer_is_the_selection_with_latency_and_tokens(endpoint):
    e = endpoint(("json", completion('{"object": 3, "reason": "it lies on the target"}')))
    sel = vlm(e.base_url).select(obs4())
    assert sel.index == 3 and sel.probs[3] == 1.0
    assert sel.info["answer"] == 3 and sel.info["fallback"] is None
    assert sel.info["attempts"][0]["outcome"] == "ok" and sel.info["attempts"][0]["latency_s"] > 0
    assert sel.info["prompt_tokens"] == 812 and sel.info["completion_tokens"] == 9
    (request,) = e.requests
    assert request["path"] == "/v1/chat/completions" and request["auth"] == f"Bearer {KEY}"
    assert request["body"]["model"] == "fake-4o"
    images = [part for part in request["body"]["messages"][0]["content"] if part["type"] == "image_url"]
    assert len(images) == 2 and all(p["image_url"]["url"].startswith("data:image/png;base64,") for p in images)


def test_failures_are_retried_then_answered(endpoint):
    e = endpoint(("status", 503), ("json", completion("I think object 2")), ("json", completion('```json\n{"object": 1}\n```')))
    sel = vlm(e.base_url).select(obs4())
    assert sel.index == 1 and sel.info["fallback"] is None
    assert [a["outcome"] for a in sel.info["attempts"]] == ["http_503", "malformed", "ok"]
    assert len(e.requests) == 3


def test_refusals_and_out_of_range_answers_end_in_the_recorded_fallback(endpoint):
    e = endpoint(
        ("json", completion(refusal="I can't help with that.")), ("json", completion('{"object": 9}')), ("json", completion(None, finish="content_filter"))
    )
    obs = obs4()
    sel = vlm(e.base_url).select(obs)
    assert [a["outcome"] for a in sel.info["attempts"]] == ["refusal", "out_of_range", "refusal"]
    assert sel.info["fallback"] == {"reason": "refusal", "selector": "proximity"} and sel.info["answer"] is None
    assert sel.index == make_selector("proximity").select(obs).index


def test_a_timeout_is_retried_within_the_bound(endpoint):
    e = endpoint(("hang", None), ("json", completion('{"object": 0, "reason": "free"}')))
    sel = vlm(e.base_url, timeout=0.3, max_retries=1).select(obs4())
    assert [a["outcome"] for a in sel.info["attempts"]] == ["timeout", "ok"] and sel.index == 0


def test_an_unauthorised_key_is_not_retried(endpoint):
    e = endpoint(("status", 401), ("json", completion('{"object": 1}')))
    sel = vlm(e.base_url).select(obs4())
    assert [a["outcome"] for a in sel.info["attempts"]] == ["http_401"] and len(e.requests) == 1
    assert sel.info["fallback"]["reason"] == "http_401"


def test_the_key_never_appears_in_records_or_repr(endpoint, monkeypatch):
    e = endpoint(("status", 500), ("echo", None))
    selector = vlm(e.base_url)
    sel = selector.select(obs4())
    assert [a["outcome"] for a in sel.info["attempts"]] == ["http_500", "http_400"] and "Bearer ***" in sel.info["attempts"][1]["detail"]
    assert KEY not in json.dumps(to_jsonable(sel.info)) and KEY not in repr(selector)
    for variable in KEY_VARIABLES:
        monkeypatch.delenv(variable, raising=False)
    monkeypatch.setenv(KEY_VARIABLES[0], "sk-from-env")
    e2 = endpoint(("json", completion('{"object": 2}')))
    make_selector("vlm", base_url=e2.base_url, model="m", retry_backoff_s=0).select(obs4())
    assert e2.requests[0]["auth"] == "Bearer sk-from-env"


def test_an_unreachable_endpoint_falls_back(endpoint):
    e = endpoint()
    url = e.base_url
    e.close()  # nothing listens there now
    sel = vlm(url, max_retries=1).select(obs4())
    assert [a["outcome"] for a in sel.info["attempts"]] == ["transport", "transport"] and sel.info["fallback"]["reason"] == "transport"


def test_the_stub_is_deterministic_and_offline():
    obs = observation_from_boxes([square(B), square(A), square(C)], target=None, prior=(50.0, 50.0))
    first, second = (make_selector("vlm", client="stub").select(obs) for _ in range(2))
    assert first.index == second.index == make_selector("proximity").select(obs).index
    assert first.info["model"] == "stub" and first.info["attempts"][0]["outcome"] == "ok"


def test_configuration_errors_name_what_is_missing():
    with pytest.raises(VLMError, match="base_url"):
        make_selector("vlm", model="m")
    with pytest.raises(VLMError, match="model"):
        make_selector("vlm", base_url="http://127.0.0.1:9/v1")
    with pytest.raises(ValueError, match="max_retries"):
        make_selector("vlm", client="stub", max_retries=-1)
    with pytest.raises(ValueError, match="client"):
        make_selector("vlm", client="carrier-pigeon")


@pytest.mark.parametrize(
    "content, outcome",
    [
        ('{"object": true}', "malformed"),
        ('{"object": 1, "extra": 2}', "malformed"),
        ('{"object": "1"}', "malformed"),
        ("[1]", "malformed"),
        ('{"object": -1}', "out_of_range"),
        ("", "malformed"),
    ],
)
def test_the_schema_is_strict(content, outcome):
    from unveiler.selectors.vlm import AttemptFailed

    with pytest.raises(AttemptFailed) as info:
        parse_answer(ChatReply(content), 4)
    assert info.value.outcome == outcome


def test_the_scene_image_numbers_every_object():
    obs = obs4()
    image = numbered_scene_image(obs, scale=4)
    assert image.shape == (400, 400, 3) and image.dtype == np.uint8
    assert (image == [255, 0, 0]).all(-1).any()  # the red circle at the target prior
    url = build_messages(obs)[0]["content"][0]["image_url"]["url"]
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (400, 400, 3)


def test_structured_output_is_asked_for_and_an_answer_in_prose_is_accepted(endpoint):
    """Issue 17, finding 9: the request carries the answer's JSON schema as response_format, and
    exactly one object of the schema inside prose is the answer, recorded as "embedded"."""
    e = endpoint(("json", completion('Sure! The answer is {"object": 2, "reason": "it covers the target"} because nothing lies on it.')))
    sel = vlm(e.base_url).select(obs4())
    assert sel.index == 2 and sel.info["fallback"] is None
    (attempt,) = sel.info["attempts"]
    assert attempt["outcome"] == "ok" and attempt["parsed"] == "embedded" and attempt["response_format"] == "json_schema"
    requested = e.requests[0]["body"]["response_format"]
    assert requested["type"] == "json_schema" and requested["json_schema"]["schema"]["required"] == ["object", "reason"]
    assert sel.info["response_format"] == "json_schema" and sel.info["response_format_rejected"] == []


def test_an_endpoint_that_rejects_json_schema_gets_json_mode_then_none_and_it_is_remembered(endpoint):
    """Issue 17, finding 9: a 400 naming response_format moves the client to plain JSON mode, then
    to no response_format, at once and for every later decision of the same selector."""
    e = endpoint(("json", completion('{"object": 1}')), ("json", completion('{"object": 3}')), rejects=("json_schema",))
    selector = vlm(e.base_url)
    first, second = selector.select(obs4()), selector.select(obs4())
    assert (first.index, second.index) == (1, 3)
    assert [(r["body"].get("response_format") or {}).get("type") for r in e.requests] == ["json_schema", "json_object", "json_object"]
    assert first.info["attempts"][0]["response_format"] == "json_object" and first.info["attempts"][0]["parsed"] == "json"
    assert second.info["response_format_rejected"] == ["json_schema"] and len(second.info["attempts"]) == 1

    e2 = endpoint(("json", completion('```json\n{"object": 0}\n```')), rejects=("json_schema", "json_object"))
    sel = vlm(e2.base_url).select(obs4())
    assert sel.index == 0 and "response_format" not in e2.requests[-1]["body"] and len(e2.requests) == 3
    assert sel.info["attempts"][0] | {"latency_s": 0} == {
        "outcome": "ok",
        "latency_s": 0,
        "prompt_tokens": 812,
        "completion_tokens": 9,
        "response_format": "none",
        "parsed": "fenced",
    }
    assert sel.info["response_format_rejected"] == ["json_schema", "json_object"]
    fresh = vlm(e2.base_url, response_format="none")
    assert fresh.client.response_format == "none"


def test_an_other_400_is_not_a_format_rejection(endpoint):
    """Issue 17, finding 9: only a 400 that names response_format changes the format; any other
    400 is the failed attempt it was (not retried)."""
    e = endpoint(("status", 400))
    sel = vlm(e.base_url).select(obs4())
    assert [a["outcome"] for a in sel.info["attempts"]] == ["http_400"] and len(e.requests) == 1
    assert sel.info["response_format"] == "json_schema" and sel.info["response_format_rejected"] == []


@pytest.mark.parametrize(
    "content, index, parsed",
    [
        ('Sure! The answer is {"object": 2} because it is free.', 2, "embedded"),
        ('I pick {"object": 1, "reason": "on top"}. Again: {"object": 1, "reason": "on top"}', 1, "embedded"),
        ('Considering {"note": "a"} I answer {"object": 3}', 3, "embedded"),
        ('{"object": 0}', 0, "json"),
    ],
)
def test_one_object_of_the_schema_in_prose_is_the_answer(content, index, parsed):
    """Issue 17, finding 9: one object of the schema (equal repeats once) in prose is accepted."""
    from unveiler.selectors.vlm import parse_reply

    assert parse_reply(ChatReply(content), 4) == (index, parsed)


@pytest.mark.parametrize(
    "content, outcome",
    [
        ('Either {"object": 1} or {"object": 2}, both work.', "malformed"),
        ("I think object 2 {because} it is on top", "malformed"),
        ('The answer is {"answer": {"object": 2}}', "malformed"),
        ('Sure: {"object": 7}', "out_of_range"),
        ('Sure: {"object": "2"}', "malformed"),
    ],
)
def test_two_objects_or_none_in_prose_are_still_unparseable(content, outcome):
    """Issue 17, finding 9: two different objects, none, or one out of range are rejected as before."""
    from unveiler.selectors.vlm import AttemptFailed

    with pytest.raises(AttemptFailed) as info:
        parse_answer(ChatReply(content), 4)
    assert info.value.outcome == outcome


def test_prose_answers_are_retried_when_unparseable(endpoint):
    """Issue 17, finding 9: an ambiguous prose answer is retried as a malformed one always was."""
    e = endpoint(("json", completion('{"object": 1} or maybe {"object": 2}')), ("json", completion('OK: {"object": 2}')))
    sel = vlm(e.base_url).select(obs4())
    assert [a["outcome"] for a in sel.info["attempts"]] == ["malformed", "ok"] and sel.index == 2


def test_vlm_option_types_are_checked():
    """Issue 17, finding 10: option type errors name the option (not a comparison TypeError)."""
    for options, name in [
        ({"timeout": "soon"}, "timeout"),
        ({"scale": 2.5}, "scale"),
        ({"retry_backoff_s": "x"}, "retry_backoff_s"),
        ({"response_format": "xml"}, "response_format"),
        ({"model": 4}, "model must be text"),
        ({"fallback": 3}, "fallback must be a selector name"),
    ]:
        with pytest.raises(ValueError, match=name):
            make_selector("vlm", client="stub", **options)
