"""The ``openai:MODEL`` backend against real servers on 127.0.0.1.

- llama.cpp's OpenAI-compatible server (the C++ one, from xllamacpp's prebuilt wheel) with the
  same SmolLM2 GGUF the local backend uses, started and stopped by the module fixture;
- a small ``http.server`` that fails with 503 a set number of times before
  answering, for the retry and back-off path.
"""

import json
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from test_llm import is_valid_prefix

from cerlla.domain.expression import parse
from cerlla.parser.llm import ModelUnavailable, OpenAIModel, smollm2_gguf
from cerlla.parser.parsers import InContextParser
from cerlla.parser.store import Example, ExampleStore

MODEL_ALIAS = "smollm2-135m"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


LLAMA_SERVER = """
import os, sys, time
import xllamacpp
params = xllamacpp.CommonParams()
params.model.path, params.model_alias, params.port = sys.argv[1], {sys.argv[2]}, int(sys.argv[3])
params.n_ctx = 2048
params.cpuparams.n_threads = params.cpuparams_batch.n_threads = len(os.sched_getaffinity(0))
server = xllamacpp.Server(params)
print("listening on", server.listening_address, flush=True)
while True:
    time.sleep(60)
"""
"""llama.cpp's own C++ server (xllamacpp's prebuilt wheel) on 127.0.0.1: argv GGUF, alias, port;
it serves until the process is stopped."""


@pytest.fixture(scope="module")
def llama_server(tmp_path_factory):
    """``http://127.0.0.1:PORT/v1`` of a llama.cpp server, up until the module's tests end
    (its log goes to a file: a pipe nobody reads would fill and stall it)."""
    port = free_port()
    log = (tmp_path_factory.mktemp("llama") / "server.log").open("w")
    server = subprocess.Popen([sys.executable, "-c", LLAMA_SERVER, str(smollm2_gguf()), MODEL_ALIAS, str(port)],
                              stdout=log, stderr=subprocess.STDOUT)
    base_url = f"http://127.0.0.1:{port}/v1"
    deadline = time.monotonic() + 120
    while True:
        try:
            urllib.request.urlopen(f"{base_url}/models", timeout=2).read()
            break
        except OSError:
            if server.poll() is not None:
                pytest.fail(f"the llama.cpp server exited: {Path(log.name).read_text()[-2000:]}")
            if time.monotonic() > deadline:
                server.kill()
                pytest.fail("the llama.cpp server did not answer within 120 s")
            time.sleep(0.5)
    yield base_url
    server.terminate()
    server.wait(timeout=30)
    log.close()


@pytest.mark.slow
def test_grammar_constrained_answers_from_a_llama_cpp_server_are_expressions(llama_server):
    model = OpenAIModel(MODEL_ALIAS, base_url=llama_server)
    messages = [{"role": "user", "content": "pick up a red ball"}]
    answers = model.complete(messages, 3, 1.0, max_new_tokens=24, constrained=True)
    assert len(answers) == 3
    for answer in answers:                    # the server honours the grammar sent as extra_body
        assert is_valid_prefix(answer), answer
    greedy = model.complete(messages, 4, 0.0, max_new_tokens=24, constrained=True)
    assert len(greedy) == 4 and len(set(greedy)) == 1 and is_valid_prefix(greedy[0])
    beam = model.complete(messages, 2, 1.0, max_new_tokens=24, constrained=True, greedy_first=True)
    assert len(beam) == 3 and beam[0] == greedy[0]                 # the T=0 answer, then the samples


@pytest.mark.slow
def test_the_paper_parser_runs_on_the_server_and_bad_answers_are_failed_candidates(llama_server):
    store = ExampleStore()
    store.add(Example("pick up a red object", "Symbol_3", 1.0, 0))
    store.add(Example("pick up a ball", "Symbol_5", 1.0, 0))
    parser = InContextParser(OpenAIModel(MODEL_ALIAS, base_url=llama_server), store)
    candidates = parser.propose("pick up a red ball", 10, 1.0)  # unconstrained: whatever the model says
    assert isinstance(candidates, list) and len(candidates) <= 10
    for text in candidates:                   # only candidates that parse survive extraction
        parse(text)
    greedy = parser.greedy(["pick up a red ball", "pick up a ball"])
    assert len(greedy) == 2 and all(isinstance(g, str) for g in greedy)


def test_an_unreachable_server_is_a_clear_error():
    model = OpenAIModel(MODEL_ALIAS, base_url=f"http://127.0.0.1:{free_port()}/v1", timeout=2, max_retries=1)
    with pytest.raises(ModelUnavailable, match="cannot reach the server at http://127.0.0.1"):
        model.complete("pick up a key", 1, 0.0)


class MisbehavingChat(BaseHTTPRequestHandler):
    """``/v1/chat/completions`` that misbehaves on purpose, by the model name asked for:
    ``flaky`` (503 ``failures`` times, then an answer), ``busy`` (429 likewise), ``locked`` (401),
    ``bad`` (400), ``nogrammar`` (400 while the request holds a ``grammar`` field), ``empty``
    (``{}``), ``nochoices`` (``{"choices": []}``), ``numbers`` (content 42), ``garbled`` (200 with
    a body that is not JSON), ``silent`` (accepts and never answers in time); any other: 404."""

    failures, calls = 0, []
    answer = {"id": "x", "object": "chat.completion", "created": 0, "model": "m",
              "choices": [{"index": 0, "finish_reason": "stop",
                           "message": {"role": "assistant", "content": "Symbol_1 & ~Symbol_2"}}]}

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).calls.append(body)
        model, failing = body["model"], len(type(self).calls) <= self.failures
        if model == "flaky" and failing:
            return self.reply(503, {"error": {"message": "overloaded", "type": "server_error"}})
        if model == "busy" and failing:
            return self.reply(429, {"error": {"message": "slow down", "type": "rate_limit"}})
        if model == "locked":
            return self.reply(401, {"error": {"message": "invalid key", "type": "invalid_request_error"}})
        if model == "bad" or model == "nogrammar" and "grammar" in body:
            return self.reply(400, {"error": {"message": "unknown field grammar", "type": "invalid_request_error"}})
        if model == "empty":
            return self.reply(200, {})
        if model == "nochoices":
            return self.reply(200, {**self.answer, "choices": []})
        if model == "numbers":
            return self.reply(200, {**self.answer, "choices": [{"index": 0, "finish_reason": "stop",
                                                                "message": {"role": "assistant", "content": 42}}]})
        if model == "garbled":
            return self.reply(200, b"{not json")
        if model == "silent":
            time.sleep(3)
        if model in ("flaky", "busy", "nogrammar", "silent"):
            return self.reply(200, self.answer)
        self.reply(404, {"error": {"message": f"model {model} not found", "type": "invalid_request_error"}})

    def reply(self, status, payload):
        data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        try:
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):   # the client gave up (the silent case)
            pass

    def log_message(self, *args):
        pass


def serve(handler=MisbehavingChat, port: int = 0) -> ThreadingHTTPServer:
    """A ``handler`` server on 127.0.0.1 (``port`` 0: any free one), serving from a thread until ``shutdown()``."""
    server = ThreadingHTTPServer(("127.0.0.1", port), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


@pytest.fixture
def bad_server():
    MisbehavingChat.calls, MisbehavingChat.failures = [], 0
    server = serve()
    yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    server.shutdown()


@pytest.mark.parametrize("model", ["flaky", "busy"])
def test_5xx_and_429_are_retried_by_the_client_with_back_off_then_answered(bad_server, model, monkeypatch):
    sleeps = []
    monkeypatch.setattr(time, "sleep", sleeps.append)          # the back-off, without the wait
    MisbehavingChat.failures = 2
    assert OpenAIModel(model, base_url=bad_server, max_retries=3).complete("a red ball", 1, 0.0) == [
        "Symbol_1 & ~Symbol_2"]
    assert len(MisbehavingChat.calls) == 3 and len(sleeps) == 2 and 0 < sleeps[0] <= sleeps[1]
    MisbehavingChat.calls, MisbehavingChat.failures = [], 10
    with pytest.raises(ModelUnavailable, match=r"kept failing \((503|429)\) after 2 retries"):
        OpenAIModel(model, base_url=bad_server, max_retries=2).complete("a key", 1, 0.0)
    assert len(MisbehavingChat.calls) == 3


@pytest.mark.parametrize("model, message, calls", [
    ("locked", r"refused the API key \(401\): check \$OPENAI_API_KEY", 1),
    ("missing", r"has no model 'missing' \(404\): check the name in --llm openai:MODEL", 1),
    ("bad", r"refused the request \(400\): .*unknown field grammar", 1),
    ("empty", "sent a reply without choices 3 times", 3),
    ("nochoices", "sent a reply without choices 3 times", 3),
    ("numbers", "whose content is int, not text", 3),
    ("garbled", "a reply that is not a completion", 3),
])
def test_a_misbehaving_server_gets_one_clear_error(bad_server, model, message, calls):
    with pytest.raises(ModelUnavailable, match=message):
        OpenAIModel(model, base_url=bad_server, max_retries=2).complete("a key", 1, 0.0)
    assert len(MisbehavingChat.calls) == calls             # retried only where asking again may help


def test_a_server_that_rejects_the_grammar_field_is_asked_without_it_from_then_on(bad_server):
    model = OpenAIModel("nogrammar", base_url=bad_server)
    assert model.complete("a key", 2, 1.0, constrained=True) == ["Symbol_1 & ~Symbol_2"] * 2
    assert ["grammar" in c for c in MisbehavingChat.calls] == [True, False, False]
    assert model.grammar_supported is False


def test_a_server_that_never_answers_fails_within_the_timeout(bad_server):
    start = time.monotonic()
    with pytest.raises(ModelUnavailable, match="did not answer within 1 s"):
        OpenAIModel("silent", base_url=bad_server, timeout=1, max_retries=1).complete("a key", 1, 0.0)
    assert time.monotonic() - start < 6                    # two tries of 1 s and the client's back-off


@pytest.mark.parametrize("url", ["127.0.0.1:8000/v1", "ftp://127.0.0.1/v1", "http://"])
def test_a_malformed_base_url_is_refused_at_once(url):
    with pytest.raises(ModelUnavailable, match="is not an http\\(s\\) URL"):
        OpenAIModel("m", base_url=url)


def stop(server: ThreadingHTTPServer) -> None:
    """Stop serving and close the port: a connection is refused from then on."""
    server.shutdown()
    server.server_close()


def test_a_server_that_goes_away_mid_run_and_comes_back_is_retried_until_it_answers():
    """The server answers, goes away (its port closed), and is back on the same port a second
    later: the next ``complete`` is refused, retried with the client's back-off, and answered."""
    MisbehavingChat.calls, MisbehavingChat.failures = [], 0
    server = serve()
    port = server.server_address[1]
    model = OpenAIModel("flaky", base_url=f"http://127.0.0.1:{port}/v1", timeout=5, connect_timeout=2, max_retries=4)
    assert model.complete("a red ball", 1, 0.0) == ["Symbol_1 & ~Symbol_2"]
    stop(server)
    back: list[ThreadingHTTPServer] = []
    restart = threading.Timer(1.0, lambda: back.append(serve(port=port)))
    start = time.monotonic()
    restart.start()
    try:
        assert model.complete("a key", 1, 0.0) == ["Symbol_1 & ~Symbol_2"]
    finally:
        restart.join()
        for again in back:
            stop(again)
    assert time.monotonic() - start >= 1.0               # it waited for the server, it did not fail
    assert [c["messages"][0]["content"] for c in MisbehavingChat.calls] == ["a red ball", "a key"]


def test_a_server_that_goes_away_for_good_is_a_clear_error_within_the_timeouts():
    """Gone after its first answer and never back: one ModelUnavailable, no later than every try
    timing out and the client's back-off between them (0.5 s, doubling)."""
    MisbehavingChat.calls, MisbehavingChat.failures = [], 0
    server = serve()
    url = f"http://127.0.0.1:{server.server_address[1]}/v1"
    timeout, retries = 2.0, 2
    model = OpenAIModel("flaky", base_url=url, timeout=timeout, connect_timeout=1, max_retries=retries)
    assert model.complete("a red ball", 1, 0.0) == ["Symbol_1 & ~Symbol_2"]
    stop(server)
    start = time.monotonic()
    with pytest.raises(ModelUnavailable, match=rf"cannot reach the server at {url} \(2 retries\)"):
        model.complete("a key", 1, 0.0)
    assert time.monotonic() - start < (retries + 1) * timeout + sum(0.5 * 2**n for n in range(retries))
