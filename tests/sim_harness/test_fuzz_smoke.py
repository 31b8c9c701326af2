"""`make fuzz`'s harness on a small budget: it runs, finds nothing but the documented errors,
and a mutation it makes does reach the checks (some inputs decode, most are refused)."""

from __future__ import annotations

from sim_harness.bench.fuzz import fuzz_config, fuzz_wire, main


def test_the_wire_fuzz_finds_only_wire_errors():
    r = fuzz_wire(5000, seed=3)
    assert r["unexpected"] == 0, r["exceptions"]
    assert r["decoded"] > 100 and r["wire_error"] > 1000
    assert r["decoded"] + r["wire_error"] == 5000


def test_the_config_fuzz_finds_only_one_line_value_errors():
    r = fuzz_config(150, seed=3, case_limit_s=2.0)
    assert r["unexpected"] == 0 and r["timeouts"] == 0, r["exceptions"]
    assert r["multi_line_messages"] == 0, r["exceptions"]
    assert r["accepted"] > 5 and r["value_error"] > 50


def test_main_exits_0_on_a_clean_run(capsys):
    assert main(["--wire", "500", "--config", "20"]) == 0
    assert '"unexpected": 0' in capsys.readouterr().out
