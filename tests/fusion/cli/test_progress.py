"""Progress without a terminal: lines with counts, rate and ETA, not a bar redrawn in a log file."""

from fusion.cli.progress import ProgressLines


def test_lines_report_counts_rate_and_eta_at_most_every_interval():
    now = [0.0]
    lines: list[str] = []
    progress = ProgressLines(every_s=10.0, clock=lambda: now[0], write=lines.append)
    progress.update("register", 0, 100)
    for done in range(1, 101):
        now[0] += 0.5  # two frames a second
        progress.update("register", done, 100)
    # one line every 10 s (20 frames); the last as the step ends
    assert len(lines) == 5
    assert lines[0] == "register: 20/100 (20 %), 2.00 /s, ETA 40 s"
    assert lines[-1] == "register: 100/100 (100 %), 2.00 /s, done"


def test_a_one_shot_step_prints_once_when_done():
    lines: list[str] = []
    progress = ProgressLines(clock=lambda: 5.0, write=lines.append)
    progress.update("odometry", 0, 1)
    progress.update("odometry", 1, 1)
    assert lines == ["odometry: 1/1 (100 %), 0.00 /s, done"]
