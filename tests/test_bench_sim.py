"""bevenv bench's simulator rows: wall and thread CPU medians of lock-stepped twins."""

from bevenv.eval.bench_sim import bench_scenario, format_sim_bench


def test_a_scenario_row_has_wall_and_cpu_ratios():
    row = bench_scenario("Highway", steps=3, sizes={"default": (32, 16), "nuscenes": (48, 32)})
    for label in ("default", "nuscenes"):
        assert row.raw_ms[label] > 0 and row.bevenv_ms[label] > 0 and row.raw_cpu_ms[label] > 0 and row.bevenv_cpu_ms[label] > 0
        assert row.cpu_ratio(label) == row.bevenv_cpu_ms[label] / row.raw_cpu_ms[label]
    text = format_sim_bench([row])
    assert f"Highway {row.cpu_ratio('default'):.2f}x / {row.cpu_ratio('nuscenes'):.2f}x" in text and "load average" in text
