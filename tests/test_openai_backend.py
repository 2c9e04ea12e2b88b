"""The ``openai:MODEL`` backend against real servers on 127.0.0.1.

- llama-cpp-python's OpenAI-compatible server with the same SmolLM2 GGUF the
  local backend uses, started and stopped by the module fixture;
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

from cerlla.domain.expression import parse
from cerlla.parser.llm import ModelUnavailable, OpenAIModel, smollm2_gguf
from cerlla.parser.parsers import InContextParser
from cerlla.parser.store import Example, ExampleStore
from test_llm import is_valid_prefix

MODEL_ALIAS = "smollm2-135m"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def llama_server(tmp_path_factory):
    """``http://127.0.0.1:PORT/v1`` of a llama.cpp server, up until the module's tests end
    (its log goes to a file: a pipe nobody reads would fill and stall it)."""
    port = free_port()
    log = (tmp_path_factory.mktemp("llama") / "server.log").open("w")
    server = subprocess.Popen(
        [sys.executable, "-m", "llama_cpp.server", "--model", str(smollm2_gguf()), "--model_alias", MODEL_ALIAS,
         "--host", "127.0.0.1", "--port", str(port), "--n_ctx", "2048", "--n_threads", "2"],
        stdout=log, stderr=subprocess.STDOUT)
    base_url = f"http://127.0.0.1:{port}/v1"
    deadline = time.monotonic() + 120
    while True:
        try:
            urllib.request.urlopen(f"{base_url}/models", timeout=2).read()
            break
        except OSError:
            if server.poll() is not None:
                pytest.fail(f"llama_cpp.server exited: {Path(log.name).read_text()[-2000:]}")
            if time.monotonic() > deadline:
                server.kill()
                pytest.fail("llama_cpp.server did not answer within 120 s")
            time.sleep(0.5)
    yield base_url
    server.terminate()
    server.wait(timeout=30)
    log.close()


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


class FlakyChat(BaseHTTPRequestHandler):
    """``/v1/chat/completions`` that answers 503 ``failures`` times, then a fixed completion;
    any other model than ``known`` gets 404, as OpenAI's API does."""

    failures, known, calls = 0, "flaky", []

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).calls.append(body)
        if body["model"] != self.known:
            return self.reply(404, {"error": {"message": f"model {body['model']} not found", "type": "invalid_request_error"}})
        if len(type(self).calls) <= self.failures:
            return self.reply(503, {"error": {"message": "overloaded", "type": "server_error"}})
        self.reply(200, {"id": "x", "object": "chat.completion", "created": 0, "model": self.known,
                         "choices": [{"index": 0, "finish_reason": "stop",
                                      "message": {"role": "assistant", "content": "Symbol_1 & ~Symbol_2"}}]})

    def reply(self, status, payload):
        data = json.dumps(payload).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, *args):
        pass


@pytest.fixture
def flaky_server():
    FlakyChat.calls = []
    server = ThreadingHTTPServer(("127.0.0.1", 0), FlakyChat)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    server.shutdown()


def test_retries_with_back_off_on_5xx_then_succeeds(flaky_server, monkeypatch):
    sleeps = []
    monkeypatch.setattr(time, "sleep", sleeps.append)          # the back-off, without the wait
    FlakyChat.failures = 2
    model = OpenAIModel("flaky", base_url=flaky_server, max_retries=3)
    assert model.complete("pick up a red ball", 1, 0.0) == ["Symbol_1 & ~Symbol_2"]
    assert len(FlakyChat.calls) == 3 and sleeps == [1.0, 2.0]
    FlakyChat.calls, FlakyChat.failures = [], 10
    with pytest.raises(ModelUnavailable, match="kept failing \\(503\\)"):
        OpenAIModel("flaky", base_url=flaky_server, max_retries=2).complete("pick up a key", 1, 0.0)
    assert len(FlakyChat.calls) == 3


def test_an_unknown_model_is_a_clear_error(flaky_server):
    with pytest.raises(ModelUnavailable, match="has no model 'gpt-nothing'"):
        OpenAIModel("gpt-nothing", base_url=flaky_server).complete("pick up a key", 1, 0.0)
