"""The demo's printed summary: the late-command line (where a late command's time went), the steal line."""

from pathlib import Path

from services.tools import demo


def summary(late):
    return {"ok": False, "mode": "realtime", "segments": 4, "n": 5, "moves": 1, "seed": 1, "sim_time_s": 6.0,
            "wall_time_s": 16.0, "ticks": 600, "missed_deadlines": 3, "per_segment": [], "v_max": 0.01,
            "a_max": 0.01, "max_constraint_residual": 1e-18, "checks": {"deadlines": False},
            "machine": {"cpus": 2, "load_avg_1min": [1.0, 2.0], "steal_percent": 0.0},
            "steal_by_tick": {"ticks": 600, "ticks_with_steal": 0, "missed_ticks": 1, "missed_ticks_with_steal": 0,
                              "window_ticks": 3},
            "late_commands": late}


def test_late_commands_print_the_median_split(capsys):
    demo.print_summary(summary([[241, 3, 14.0, 12.5], [242, 0, 30.0, 2.0], [242, 1, 20.0, 3.0]]), Path("out"))
    out = capsys.readouterr().out
    assert "3 late command(s) timed: 20.0 ms (median) from the tick's measurement to the sim, 3.0 ms of it " \
           "until the controller published (max 30.0 / 12.5 ms" in out


def test_unstamped_late_commands_print_without_a_split(capsys):
    demo.print_summary(summary([[241, 3, 14.0, None]]), Path("out"))
    assert "1 late command(s) timed: 14.0 ms (median) from the tick's measurement to the sim, nan ms" \
        in capsys.readouterr().out


def test_no_late_commands_no_line(capsys):
    demo.print_summary(summary([]), Path("out"))
    assert "late command" not in capsys.readouterr().out


def test_cpu_line_sums_the_roles_and_names_the_budgets_in_realtime_only(capsys):
    s = summary([])
    s["cpu"] = {"window_s": 5.4, "budget": {"chain": 35.0, "observers": 25.0}, "chain": 30.0, "observers": 24.0,
                "percent": {"sim": 14.0, "controller/0": 4.0, "controller/1": 4.5, "encoder/0": 3.0, "encoder/1": 3.0,
                            "trajectory": 1.5, "logger": 12.0, "demo": 10.0, "router": 1.0, "planner": 1.0,
                            "total": 54.0}}
    demo.print_summary(s, Path("out"))
    out = capsys.readouterr().out
    assert "CPU over the move, % of one core: chain 30, observers 24 (budgets at 100 Hz x 4: 35 / 25)" in out
    assert "sim 14.0, logger 12.0, demo 10.0, controller 8.5 (2), encoder 6.0 (2), trajectory 1.5," in out
    s["mode"] = "lockstep"
    demo.print_summary(s, Path("out"))
    assert "CPU over the move, % of one core: chain 30, observers 24\n" in capsys.readouterr().out


def test_the_machine_line_gives_the_core_speed_when_it_was_timed(capsys):
    demo.print_summary(summary([]), Path("out"))
    assert "host steal 0.0 % of its CPU time\n" in capsys.readouterr().out
    s = summary([])
    s["machine"]["speed_ns_per_op"] = {"p50": 240.0, "min": 131.0, "max": 262.5, "n": 18}
    demo.print_summary(s, Path("out"))
    assert ("host steal 0.0 % of its CPU time, a Python loop at 240 ns/iteration (p50; 131-262.5 over 18 probes)\n"
            in capsys.readouterr().out)


def test_no_cpu_figures_no_line(capsys):
    demo.print_summary(summary([]), Path("out"))
    assert "CPU over the move" not in capsys.readouterr().out


def test_the_steal_line_names_the_window_of_a_missed_tick(capsys):
    s = summary([])
    demo.print_summary(s, Path("out"))
    assert ("0 of the 1 ticks with a missed deadline had host steal around them (ticks k-1..k+1), against 0.0 % "
            "of all ticks") in capsys.readouterr().out
    s["steal_by_tick"]["window_ticks"] = 15  # 500 Hz: one reading per 10 ms, blocks of 5 ticks
    demo.print_summary(s, Path("out"))
    assert "had host steal around them (the 15 ticks around each), against" in capsys.readouterr().out
