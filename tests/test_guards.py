"""Guards and progress (issue #9 item 4): a job expected to run more checks than --max-checks
fails fast naming --resolution (exit 2) unless --force or --progress; --progress draws a bar on
stderr; a repair whose time budget runs out says so and exits 1, never hangs."""

import json
import re

import numpy as np

from conftest import run_cli


def export_walls(tmp_path):
    r = run_cli("scenes", "export", "walls", tmp_path)
    assert r.returncode == 0, r.stderr
    return tmp_path / "walls.xml", tmp_path / "walls.original.npy"


def test_check_above_the_limit_fails_fast_naming_resolution(tmp_path):
    _, path = export_walls(tmp_path)
    r = run_cli("check", "walls", path, "--max-checks", 100)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()[-1]
    assert err.startswith("pathmod: error:") and "--resolution" in err and "--force" in err
    assert "Path length" not in r.stdout  # nothing was checked
    # a coarser resolution brings it under the limit
    r = run_cli("check", "walls", path, "--max-checks", 2000, "--resolution", 1.0, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["nodes"] == len(np.load(path))


def test_repair_above_the_limit_fails_fast_and_force_or_progress_run_it(tmp_path):
    _, path = export_walls(tmp_path)
    out = tmp_path / "out.npy"
    r = run_cli("repair", "walls", path, "-o", out, "--max-checks", 100)
    assert r.returncode == 2 and "--resolution" in r.stderr and not out.exists()
    r = run_cli("repair", "walls", path, "-o", out, "--max-checks", 100, "--force")
    assert r.returncode == 0, r.stderr
    assert "result: ACCEPTED" in r.stdout and out.exists()
    r = run_cli("repair", "walls", path, "-o", out, "--max-checks", 100, "--progress", "--seed", 1)
    assert r.returncode == 0, r.stderr
    assert "checks" in r.stderr and "%" in r.stderr  # tqdm's bar, on stderr only
    assert "%|" not in r.stdout


def test_check_with_progress_prints_a_bar_that_reaches_the_estimate(tmp_path):
    _, path = export_walls(tmp_path)
    r = run_cli("check", "walls", path, "--max-checks", 10, "--progress", "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["nodes"] > 0
    assert "100%" in r.stderr  # a check of a path runs at most the estimate, here exactly it if all edges are free


def test_a_spent_time_budget_is_a_clear_not_accepted(tmp_path):
    _, path = export_walls(tmp_path)
    out = tmp_path / "out.npy"
    r = run_cli("repair", "walls", path, "-o", out, "--time-budget", 1e-6, "--json", tmp_path / "r.json")
    assert r.returncode == 1, r.stderr
    assert "NOT ACCEPTED: time budget (1e-06 s) ran out" in r.stdout
    rep = json.loads((tmp_path / "r.json").read_text())
    assert not rep["accepted"] and any(x.startswith("time budget") for x in rep["reasons"])
    r = run_cli("repair", "walls", path, "-o", out, "--time-budget", -1)
    assert r.returncode == 2 and "--time-budget" in r.stderr


def test_progress_header_bar_and_result_line_agree(tmp_path):
    # one total (issue 21): the header's estimate is the bar's starting total, and the bar ends
    # at the count the result line prints (before: "about 1,002" in the header, a bar to
    # 3.00k that ran to 11.4k, and 10447 on the result line)
    _, path = export_walls(tmp_path)
    r = run_cli("repair", "walls", path, "-o", tmp_path / "out.npy", "--progress", "--seed", 1)
    assert r.returncode == 0, r.stderr
    num = lambda s: int(s.replace(",", ""))  # noqa: E731
    header = num(re.search(r"about ([0-9,]+) checks", r.stdout).group(1))
    bars = re.findall(r"\|\s*([0-9,]+)/([0-9,]+) checks", r.stderr)
    assert bars, r.stderr
    assert num(bars[0][1]) == header
    final = num(re.search(r"result: ACCEPTED in [0-9.]+ ms, ([0-9,]+) validity checks", r.stdout).group(1))
    assert (num(bars[-1][0]), num(bars[-1][1])) == (final, final)
    assert final > header  # the repair searched beyond evaluating the path
    # check: the header's estimate, the bar and the count printed after the table agree too
    r = run_cli("check", "walls", path, "--progress")
    assert r.returncode == 0, r.stderr
    header = num(re.search(r"about ([0-9,]+) checks", r.stdout).group(1))
    bars = re.findall(r"\|\s*([0-9,]+)/([0-9,]+) checks", r.stderr)
    counted = num(re.search(r"([0-9,]+) validity checks", r.stdout).group(1))
    assert num(bars[0][1]) == header and (num(bars[-1][0]), num(bars[-1][1])) == (counted, counted)
