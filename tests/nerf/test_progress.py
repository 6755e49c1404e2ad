"""``n3dr.nerf.progress.PhaseProgress``: start, throttled k/n and done lines."""

from __future__ import annotations

from n3dr.nerf.progress import PhaseProgress, quiet


def test_lines_are_throttled_to_one_per_interval():
    out: list[str] = []
    ph = PhaseProgress(out.append, "held-out", 16, "views", every_s=3600.0).start("64x48 px")
    for k in range(1, 17):
        ph.step(k)  # none due within the hour
    t = ph.done()
    assert out == ["held-out: 16 views, 64x48 px", f"held-out: done in {t:.1f} s"] and t >= 0.0


def test_every_step_is_a_line_at_interval_zero():
    out: list[str] = []
    ph = PhaseProgress(out.append, "video", 3, "frames", every_s=0.0).start()
    for k in range(1, 4):
        ph.step(k)
    ph.step(5, "pose-refinement iters", 20)
    assert out[0] == "video: 3 frames"
    assert [s.rsplit(",", 1)[0] for s in out[1:]] == ["video: 1/3 frames", "video: 2/3 frames", "video: 3/3 frames",
                                                      "video: 5/20 pose-refinement iters"]
    assert all(s.endswith(" s") for s in out[1:])


def test_without_a_callable_nothing_is_said():
    ph = quiet("mesh", 10, "points").start("x")
    ph.step(1)
    ph.say("y")
    assert ph.done() >= 0.0
