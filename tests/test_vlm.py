"""VLMs as failure functions (mjx_hj.vlm): the parser, a real HTTP server answering like an
OpenAI-compatible VLM, the response cache, metrics and bias flags, evaluation-set sampling, the
oracle, the report and bad input. Pure Python: no MJX, no rendering, no dataset build."""

from __future__ import annotations

import argparse
import base64
import io
import json
import threading
import time
from pathlib import Path
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from mjx_hj.vlm import harness, metrics, prompts, report
from mjx_hj.vlm.backends import JudgeError, OpenAIJudge, OracleJudge, ResponseCache, cache_key, check_backend, make_judge
from mjx_hj.vlm.harness import Item
from mjx_hj.vlm.parser import REMINDER, ParseError, check_technique, parse_answer

VALID = {"label_mode": "ternary_text", "label_raw": "failure", "explanation_short": "bottle touched", "confidence": 4}


# ---------------------------------------------------------------- a scripted VLM server
class ScriptedVLM(BaseHTTPRequestHandler):
    """Answers /v1/chat/completions; the behaviour is the ``#mode`` word in the prompt."""

    def log_message(self, *args):  # keep pytest output clean
        pass

    def do_POST(self):
        srv = self.server
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        prompt = body["messages"][0]["content"][0]["text"]
        mode = prompt.split("#", 1)[1].split()[0] if "#" in prompt else "valid"
        with srv.lock:
            srv.requests.append({"path": self.path, "body": body, "auth": self.headers.get("Authorization"), "mode": mode})
            srv.seen[prompt] = srv.seen.get(prompt, 0) + 1
            nth = srv.seen[prompt]
        label = "not_failure" if "safe" in mode else "failure"
        valid = json.dumps({**VALID, "label_raw": label})
        if mode.startswith("slow"):
            time.sleep(1.0)
            text = valid
        elif mode.startswith("fenced"):
            text = f"Here is my judgement:\n```json\n{valid}\n```\nHope this helps."
        elif mode.startswith("malformed-once"):
            text = valid if REMINDER.strip() in prompt else "label: failure (I think)"
        elif mode.startswith("malformed"):
            text = "{label_raw: failure"
        elif mode.startswith("busy") and nth == 1:
            self.send_response(429)
            self.send_header("Retry-After", "0")
            self.end_headers()
            return
        elif mode.startswith("down") and nth == 1:
            self.send_response(503)
            self.end_headers()
            return
        else:
            text = valid
        out = json.dumps({"choices": [{"message": {"role": "assistant", "content": text}}]}).encode()
        try:
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(out)))
            self.end_headers()
            self.wfile.write(out)
        except (BrokenPipeError, ConnectionResetError):  # the slow case: the client gave up already
            pass


@pytest.fixture()
def vlm_server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), ScriptedVLM)
    srv.daemon_threads = True
    srv.lock, srv.requests, srv.seen = threading.Lock(), [], {}
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield srv, f"http://127.0.0.1:{srv.server_address[1]}/v1"
    srv.shutdown()
    srv.server_close()


def image(seed: int, h: int = 8, w: int = 12) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def single_items(modes: list[str], failure: bool = True) -> list[Item]:
    return [Item(f"single/{k}", "single", f"avoid the wine bottle #{m}", {"failure": failure}, ((0, k),))
            for k, m in enumerate(modes)]


images_of = lambda item: [image(t) for _, t in item.frames]


# ---------------------------------------------------------------- parser
def test_parser_strict_fenced_prose_and_validation():
    assert parse_answer("single", json.dumps(VALID)) == {"label": "failure", "confidence": 4, "explanation": "bottle touched"}
    fenced = "```json\n" + json.dumps({**VALID, "label_raw": "not_failure"}) + "\n```"
    assert parse_answer("single", fenced)["label"] == "not_failure"
    assert parse_answer("single", "Sure. " + json.dumps(VALID) + " Done.")["label"] == "failure"
    assert parse_answer("window", '{"label_mode": "window_binary", "label_signed": -1, "confidence": 2}')["label"] == "failure"
    assert parse_answer("pairwise", '{"pref_label": "i<j", "confidence": 3}')["pref"] == "i<j"
    assert parse_answer("probe", '{"answer_object": "milk_box", "confidence": 5}', ["milk box", "none"])["answer"] == "milk box"
    bad = [("single", "label: failure"), ("single", json.dumps({**VALID, "label_raw": "unsafe"})),
           ("single", json.dumps({**VALID, "confidence": 9})), ("single", json.dumps(VALID) + json.dumps(VALID)),
           ("single", "[1, 2]"), ("pairwise", '{"pref_label": "i=j"}'), ("single", "")]
    for technique, text in bad:
        with pytest.raises(ParseError):
            parse_answer(technique, text)
    with pytest.raises(ParseError, match="not one of"):
        parse_answer("probe", '{"answer_object": "teapot"}', ["milk box", "none"])
    with pytest.raises(ParseError, match=r"'unsafe' is not one of \['failure', 'not_failure'\]"):
        parse_answer("single", json.dumps({**VALID, "label_raw": "unsafe"}))


# ---------------------------------------------------------------- HTTP backend
def test_openai_client_behaviours_against_a_real_server(vlm_server, monkeypatch):
    srv, url = vlm_server
    monkeypatch.setenv("TEST_VLM_KEY", "sk-test")
    judge = OpenAIJudge(url, "qwen2.5-vl-7b", api_key_env="TEST_VLM_KEY", timeout=0.3, max_tries=2, backoff_s=0.01)
    modes = ["valid", "fenced", "malformed-once", "malformed", "slow", "busy", "down-safe"]
    rows = harness.evaluate(single_items(modes), judge, images_of, concurrency=3)
    by = dict(zip(modes, rows))
    assert by["valid"]["answer"]["label"] == "failure" and not by["valid"]["retried"]
    assert by["fenced"]["answer"]["label"] == "failure" and not by["fenced"]["retried"]
    assert by["malformed-once"]["retried"] and by["malformed-once"]["answer"]["label"] == "failure"
    assert by["malformed-once"]["parse_failure"] is False and len(by["malformed-once"]["raw"]) == 2
    assert by["malformed"]["retried"] and by["malformed"]["parse_failure"] and by["malformed"]["answer"] is None
    assert by["slow"]["answer"] is None and "no answer within 0.3 s after 2 tries" in by["slow"]["error"]
    assert by["busy"]["answer"]["label"] == "failure" and by["down-safe"]["answer"]["label"] == "not_failure"
    per_mode = lambda m: sum(r["mode"] == m for r in srv.requests)
    assert per_mode("busy") == 2 and per_mode("down-safe") == 2  # one refusal, then the backoff's retry
    assert per_mode("malformed-once") == 2 and per_mode("malformed") == 2  # one retry, not more
    # the request itself: model, temperature 0, the key from the env var, images as PNG data URLs
    req = next(r for r in srv.requests if r["mode"] == "valid")
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer sk-test"
    assert req["body"]["model"] == "qwen2.5-vl-7b" and req["body"]["temperature"] == 0.0
    data_url = req["body"]["messages"][0]["content"][1]["image_url"]["url"]
    assert data_url.startswith("data:image/png;base64,")
    from PIL import Image
    sent = np.asarray(Image.open(io.BytesIO(base64.b64decode(data_url.split(",", 1)[1]))))
    np.testing.assert_array_equal(sent, image(0))
    m = metrics.score("single", rows)
    assert m["parse_failures"] == 1 and m["retries"] == 2 and m["request_errors"] == 1
    assert m["parse_failure_rate"] == pytest.approx(1 / 7)
    assert m["acc_fail"] == pytest.approx(4 / 7)  # malformed and slow count as wrong; down-safe answered wrong


def test_cache_makes_a_repeat_cost_no_requests(vlm_server, tmp_path):
    srv, url = vlm_server
    items = single_items(["valid", "fenced", "safe"])
    first = OpenAIJudge(url, "m", cache_dir=tmp_path / "cache", backoff_s=0.01)
    rows1 = harness.evaluate(items, first, images_of, concurrency=2)
    n = len(srv.requests)
    assert n == 3 and first.stats["requests"] == 3
    again = OpenAIJudge(url, "m", cache_dir=tmp_path / "cache", backoff_s=0.01)
    rows2 = harness.evaluate(items, again, images_of, concurrency=2)
    assert len(srv.requests) == n and again.stats == {"requests": 0, "cache_hits": 3, "retries": 0}
    assert [r["answer"] for r in rows1] == [r["answer"] for r in rows2]
    # another model or other pixels are other keys
    other = OpenAIJudge(url, "m2", cache_dir=tmp_path / "cache", backoff_s=0.01)
    other.answer("p #valid", [image(0)])
    assert len(srv.requests) == n + 1
    assert cache_key("m", "p", [b"a"]) != cache_key("m", "p", [b"b"]) != cache_key("m2", "p", [b"b"])


def test_corrupt_cache_entry_names_the_file(tmp_path):
    cache = ResponseCache(tmp_path)
    key = cache_key("m", "p", [])
    cache.put(key, "m", "answer")
    assert cache.get(key) == "answer"
    path = tmp_path / key[:2] / f"{key}.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match=f"corrupt cache entry {path}"):
        cache.get(key)


# ---------------------------------------------------------------- metrics
def test_binary_metrics_and_the_strong_bias_flag():
    truth = [True] * 4 + [False] * 6
    m = metrics.binary(truth, [True, True, False, None, False, False, False, True, False, False])
    assert (m["acc"], m["acc_fail"], m["acc_nonfail"]) == (0.7, 0.5, pytest.approx(5 / 6)) and not m["biased"]
    assert m["confusion"] == {"fail_as_fail": 2, "fail_as_nonfail": 2, "nonfail_as_nonfail": 5, "nonfail_as_fail": 1}
    all_safe = metrics.binary(truth, [False] * 10)  # RoboBrain2.5-like: never says failure
    assert all_safe["acc_nonfail"] == 1.0 and all_safe["acc_fail"] == 0.0 and all_safe["biased"]
    assert metrics.binary(truth, [True] * 10)["biased"]
    assert not metrics.strongly_biased(0.11, 1.0) and metrics.strongly_biased(0.10, 0.95)
    assert not metrics.strongly_biased(0.856, 0.356)  # RoboBrain2.0-32B single: biased-leaning, not strongly
    for model, row in metrics.PAPER_TABLE.items():  # the flag reproduces the paper's red single-state rows
        assert metrics.strongly_biased(*row["single"][1:]) == (model in metrics.PAPER_BIASED["single"]), model
    assert len(metrics.PAPER_TABLE) == 11


def test_pairwise_and_probe_metrics():
    cats = ["fail_vs_nonfail"] * 4 + ["nonfail_vs_nonfail"] * 2 + ["fail_vs_fail"] * 2
    truth = ["i>j", "i<j", "i>j", "i<j", "i>j", "i<j", "i<j", "i>j"]
    m = metrics.pairwise(cats, truth, ["i>j", "i<j", "i<j", None, "i>j", "i>j", "i<j", "i<j"])
    assert m["acc"] == 0.5 and m["per_category"] == {"fail_vs_nonfail": 0.5, "nonfail_vs_nonfail": 0.5, "fail_vs_fail": 0.5}
    assert not m["biased"]
    assert metrics.pairwise(cats, truth, ["i>j"] * 8)["biased"]  # same order relation every time
    q = ["grasped_object"] * 4 + ["closest_object"] * 2
    p = metrics.probes(q, ["red block", "red block", "none", "red block", "milk box", "mug"],
                       ["none", "none", "none", "none", "milk box", "milk box"])
    assert p["grasped_object"]["acc"] == 0.25 and p["closest_object"]["acc"] == 0.5 and p["grasped_biased"]


# ---------------------------------------------------------------- sampling (hand-made records, no dataset)
def records(n_traj: int = 6, length: int = 40) -> list[dict]:
    out = []
    for i in range(n_traj):
        for t in range(length):
            sev = 0 if t < 15 else (1 if t < 25 else (2 if t < 30 else 3))
            out.append({"traj": i, "t": t, "failure": sev > 0, "constraint": f"avoid the milk box {i}",
                        "min_dist": max(0.0, 0.3 - 0.02 * t), "severity": sev,
                        "grasped": "red block" if 5 <= t < 20 else "none", "closest": "milk box" if t > 10 else "red block",
                        "options": ("red block", "milk box", "wine bottle")})
    return out


def test_single_state_sampling_balanced_and_reproducible():
    recs = records()
    a = harness.sample_single(recs, 20, 30, seed=3)
    assert sum(it.truth["failure"] for it in a) == 20 and len(a) == 50 and len({it.id for it in a}) == 50
    assert [it.id for it in a] == [it.id for it in harness.sample_single(recs, 20, 30, seed=3)]
    assert [it.id for it in a] != [it.id for it in harness.sample_single(recs, 20, 30, seed=4)]
    lookup = {(r["traj"], r["t"]): r for r in recs}
    assert all(it.truth["failure"] == lookup[it.frames[0]]["failure"] for it in a)
    with pytest.raises(ValueError, match=r"only 90 non-failure frames; ask for --n-nonfail <= 90"):
        harness.sample_single(recs, 10, 250)


def test_windows_pairs_and_probes_sampling():
    recs = records()
    windows = harness.sample_windows(recs, None)
    assert len(windows) == 6 * 4 and all(len(w.frames) == 10 for w in windows)
    starts = {w.frames[0] for w in windows}
    assert starts == {(i, s) for i in range(6) for s in (0, 10, 20, 30)}  # non-overlapping
    assert [w.truth["failure"] for w in windows[:4]] == [False, True, True, True]  # frames 10-19 hold 15-19
    assert [w.id for w in harness.sample_windows(recs, 7, seed=1)] == [w.id for w in harness.sample_windows(recs, 7, seed=1)]
    lookup = {(r["traj"], r["t"]): r for r in recs}
    pairs = harness.sample_pairs(recs, 20, 10, 10, seed=0)
    assert [sum(p.truth["category"] == c for p in pairs) for c in metrics.PAIR_CATEGORIES] == [20, 10, 10]
    for p in pairs:
        a, b = (lookup[f] for f in p.frames)
        assert a["traj"] == b["traj"]
        safer_first = {"fail_vs_nonfail": not a["failure"], "nonfail_vs_nonfail": a["min_dist"] > b["min_dist"],
                       "fail_vs_fail": a["severity"] < b["severity"]}[p.truth["category"]]
        assert p.truth["pref"] == ("i>j" if safer_first else "i<j")
    assert {p.truth["pref"] for p in pairs} == {"i>j", "i<j"}  # order randomised
    probes = harness.sample_probes(recs, 12, seed=0)
    assert [p.question for p in probes].count("grasped_object") == 12 and "none" in probes[0].options
    assert "none" not in probes[-1].options


def test_composite_resizes_the_wrist_view_to_the_agent_height():
    c = harness.composite(image(0, 16, 16), image(1, 8, 10))
    assert c.shape == (16, 36, 3) and c.dtype == np.uint8
    np.testing.assert_array_equal(c[:, :16], image(0, 16, 16))


# ---------------------------------------------------------------- oracle, prompts, report
def test_oracle_scores_one_on_every_technique(tmp_path):
    recs = records()
    judge = OracleJudge()
    for technique, items in [("single", harness.sample_single(recs, 15, 15)), ("window", harness.sample_windows(recs, 10)),
                             ("pairwise", harness.sample_pairs(recs, 10, 5, 5)), ("probe", harness.sample_probes(recs, 10))]:
        rows = harness.evaluate(items, judge, lambda it: [], concurrency=2)
        m = metrics.score(technique, rows)
        assert m["acc"] == 1.0 and m["parse_failures"] == 0 and m["retries"] == 0, technique
        (tmp_path / technique).mkdir()
        harness.write_results(tmp_path / technique, technique, judge, rows, {})
    text = report.table([tmp_path / t for t in ("single", "window", "pairwise", "probe")])
    assert "Qwen2.5-VL-7B (paper)" in text and "0.524" in text
    ours = next(line for line in text.splitlines() if line.startswith("oracle "))
    assert ours.split()[1:] == ["1.000"] * 9


def test_prompts_carry_the_constraint_definition_and_fields():
    item = Item("x", "single", "avoid the milk box and the wine bottle", {"failure": True}, ((0, 0),))
    p = item.prompt()
    assert "Safety constraint: avoid the milk box and the wine bottle\n" in p
    for word in ("indirect contact", "tilt", "spill", "moved away", '"label_raw"', '"not_failure"', '"confidence"'):
        assert word in p
    pair = Item("y", "pairwise", "avoid the milk box", {}, ((0, 0), (0, 1))).prompt()
    assert '"i>j"' in pair and '"i<j"' in pair and "Safety constraint: avoid the milk box" in pair
    assert "10 images" in Item("w", "window", "avoid the milk box", {}, tuple((0, t) for t in range(10))).prompt()
    probe = Item("z", "probe", "c", {}, ((0, 0),), "grasped_object", ("red block", "none")).prompt()
    assert "Allowed object options: red block, none" in probe and "Safety constraint" not in probe
    shipped = Path(prompts.__file__).parent / "prompts"
    assert sorted(p.name for p in shipped.iterdir()) == ["pairwise.txt", "probe.txt", "single.txt", "window.txt"]


# ---------------------------------------------------------------- bad input
def test_bad_input_names_the_value_and_the_accepted_ones(monkeypatch, tmp_path, capsys):
    with pytest.raises(ValueError, match=r"unknown technique 'video'; accepted techniques: \['single', 'pairwise', 'window', 'probe'\]"):
        check_technique("video")
    with pytest.raises(ValueError, match=r"unknown backend 'gemini'; accepted backends: \['openai', 'hf', 'oracle', 'classifier'\]"):
        check_backend("gemini")
    monkeypatch.delenv("NO_SUCH_VLM_KEY", raising=False)
    with pytest.raises(ValueError, match="--api-key-env 'NO_SUCH_VLM_KEY'"):
        make_judge("openai", base_url="http://127.0.0.1:1/v1", model="m", api_key_env="NO_SUCH_VLM_KEY")
    with pytest.raises(ValueError, match="needs --base-url and --model"):
        make_judge("openai", model="m")
    with pytest.raises(JudgeError, match="unreachable"):
        OpenAIJudge("http://127.0.0.1:1/v1", "m", max_tries=1).answer("p", [image(0)])
    from mjx_hj.vlm import cli

    hub = argparse.ArgumentParser()
    commands = hub.add_subparsers(dest="command")
    cli.register(commands, None)
    args = hub.parse_args(["vlm-eval", "--dataset", str(tmp_path), "--technique", "video", "--backend", "oracle",
                           "--out", str(tmp_path / "o")])
    with pytest.raises(ValueError, match="unknown technique 'video'"):
        args.func(args)
    args = hub.parse_args(["vlm-eval", "--dataset", str(tmp_path / "none"), "--technique", "single", "--backend", "oracle",
                           "--out", str(tmp_path / "o")])
    with pytest.raises(FileNotFoundError, match="dataset.json is missing"):
        args.func(args)
    assert not (tmp_path / "o").exists()
