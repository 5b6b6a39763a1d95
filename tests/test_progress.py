"""The progress bar of long commands (mjx_hj.progress): in place on a terminal, a line per update in a log."""

from __future__ import annotations

import io

from mjx_hj.progress import BAR_WIDTH, ProgressBar, bar_line, eta_text


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_bar_fills_with_progress_and_names_rate_and_eta():
    line = bar_line("dataset build", 25, 50, "trajectories", 0.25, 100.0)
    assert line == f"dataset build [{'#' * (BAR_WIDTH // 2)}{'.' * (BAR_WIDTH // 2)}] 25/50 trajectories, " \
                   "0.25 trajectories/s, ETA 1 min 40 s"
    assert "[" + "#" * BAR_WIDTH + "]" in bar_line("x", 50, 50, "t", 1.0, 0.0)
    assert "[" + "." * BAR_WIDTH + "]" in bar_line("x", 0, 50, "t", 0.0, float("inf"))
    assert [eta_text(s) for s in (42, 185, 3725, float("inf"), -1)] == ["42 s", "3 min 05 s", "1 h 02 min", "?", "?"]


def test_terminal_redraws_in_place_and_a_log_gets_lines():
    term = _Terminal()
    bar = ProgressBar("build", 10, "trajectories", term)
    for done in (1, 5, 10):
        bar.update(done, 0.5, (10 - done) / 0.5)
    bar.close()
    out = term.getvalue()
    assert out.count("\r") == 3 and out.endswith("\n") and out.count("\n") == 1
    assert out.rstrip().split("\r")[-1].startswith("build [" + "#" * BAR_WIDTH + "] 10/10")
    log = io.StringIO()
    bar = ProgressBar("build", 10, "trajectories", log)
    for done in (1, 5, 10):
        bar.update(done, 0.5, 1.0)
    bar.close()
    lines = log.getvalue().splitlines()
    assert len(lines) == 3 and "\r" not in log.getvalue() and lines[1].startswith("build [" + "#" * 15)
