"""madg.progress: plain lines off a terminal (per tenth, per step, per stage), nothing
when disabled, a rich bar on a terminal."""

from __future__ import annotations

import io

from madg.progress import Progress, is_terminal, progress


def _lines(buf: io.StringIO) -> list[str]:
    return buf.getvalue().splitlines()


def test_plain_lines_at_each_tenth_and_the_end() -> None:
    buf = io.StringIO()
    assert not is_terminal(buf)
    items = list(progress(range(25), "jobs", file=buf))
    assert items == list(range(25))
    counts = [ln.split()[1] for ln in _lines(buf)]
    # 25 steps: a line each time the tenth changes (3, 5, 8, 10, ...) and at 25/25.
    assert counts[-1] == "25/25" and len(counts) == 10
    assert all(ln.startswith("jobs: ") and ln.endswith(" s)") for ln in _lines(buf))


def test_every_step_and_an_int_total() -> None:
    buf = io.StringIO()
    assert list(progress(3, "study", file=buf, every_step=True)) == [0, 1, 2]
    assert [ln.split()[1] for ln in _lines(buf)] == ["1/3", "2/3", "3/3"]


def test_a_line_per_stage_and_log_lines() -> None:
    buf = io.StringIO()
    with Progress("generate", file=buf) as p:
        p.update(1, total=2, description="generate: solving")
        p.update(1, description="generate: solving")  # nothing new: no line
        p.update(1, description="generate: retries", info="2 left")
        p.log("a line of its own")
        p.update(2)
    assert [ln.rsplit(" (", 1)[0] for ln in _lines(buf)] == [
        "generate: solving: 1/2", "generate: retries: 1/2 2 left", "a line of its own",
        "generate: retries: 2/2 2 left"]


def test_disabled_prints_only_log_lines() -> None:
    buf = io.StringIO()
    with Progress("x", 3, file=buf, enabled=False) as p:
        p.update(3)
        p.log("kept")
    assert _lines(buf) == ["kept"]


def test_terminal_bar_draws_its_final_state() -> None:
    buf = io.StringIO()
    with Progress("train", 4, file=buf, terminal=True) as p:
        for _ in range(4):
            p.update(advance=1, info="loss=1")
        p.log("epoch line")
    text = buf.getvalue()
    assert "train" in text and "4/4" in text and "epoch line" in text
