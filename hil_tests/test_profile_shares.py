"""exhil.benchmarks.profile_shares: the shares docs/performance.md reports, from py-spy's raw (collapsed) stacks."""

from exhil.benchmarks.profile_shares import shares


def test_shares_count_each_sample_once_under_the_root_and_the_leaf_as_own_time():
    raw = ["main (/x/run.py:1);warm (/x/run.py:5);step (/x/plant.py:9) 50",          # not under the root
           "main (/x/run.py:1);A.measured_runs (/x/run.py:7);step (/x/plant.py:9) 6",
           "main (/x/run.py:1);A.measured_runs (/x/run.py:7);f (/x/g.py:2);f (/x/g.py:3);step (/x/plant.py:9) 3",
           "main (/x/run.py:1);A.measured_runs (/x/run.py:7);f (/x/g.py:2) 1", ""]
    s = shares(raw, "measured_runs")
    assert s["samples"] == 10
    assert s["inclusive"]["step (/x/plant.py)"] == 9 and s["own"]["step (/x/plant.py)"] == 9
    assert s["inclusive"]["f (/x/g.py)"] == 4            # the recursive frame once per sample
    assert s["own"]["f (/x/g.py)"] == 1 and s["own_lines"]["f (/x/g.py:2)"] == 1
