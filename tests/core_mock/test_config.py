import pytest


def test_sitl_initial_heading_overrides_the_reference_start(tmp_path):
    """sitl.initial_heading_deg (written by gcs-ilc when the mission sets it) is h0."""
    from sitl_mock.config import load_mission as load

    p = tmp_path / "m.yaml"
    p.write_text(
        "sample_time_s: 0.1\nreference: {waypoints: [[0, 10], [1, 20]]}\n"
        "sitl: {initial_heading_deg: 33.5}\n"
    )
    assert load(p).first_heading_deg == 33.5
    p.write_text("sample_time_s: 0.1\nreference: {waypoints: [[0, 10], [1, 20]]}\n")
    assert load(p).first_heading_deg == 10.0


def test_sitl_autopilot_and_yaw_rate_limit(tmp_path):
    """sitl.autopilot picks the personality and sitl.yaw_rate_limit_deg_s the yaw limit; the
    command line overrides both; absent, the personality is ideal and the limit the firmware's."""
    from sitl_mock.__main__ import build_parser, config_from_args
    from sitl_mock.config import ConfigError
    from sitl_mock.config import load_mission as load

    p = tmp_path / "m.yaml"
    p.write_text("sample_time_s: 0.1\nsitl: {autopilot: ardupilot, yaw_rate_limit_deg_s: 0}\n")
    m = load(p)
    assert (m.autopilot, m.yaw_rate_limit_deg_s) == ("ardupilot", 0.0)
    cfg = config_from_args(build_parser().parse_args(["--mission", str(p)]))
    assert (cfg.autopilot, cfg.yaw_rate_limit_deg_s) == ("ardupilot", 0.0)
    cfg = config_from_args(
        build_parser().parse_args(["--mission", str(p), "--autopilot", "px4", "--step-ms", "20"])
    )
    assert (cfg.autopilot, cfg.step_ms) == ("px4", 20.0)
    p.write_text("sample_time_s: 0.1\n")
    cfg = config_from_args(build_parser().parse_args(["--mission", str(p)]))
    assert (cfg.autopilot, cfg.yaw_rate_limit_deg_s) == ("ideal", None)
    for bad, needle in (
        ("sitl: {autopilot: betaflight}", "sitl.autopilot"),
        ("sitl: {yaw_rate_limit_deg_s: -3}", "sitl.yaw_rate_limit_deg_s"),
    ):
        p.write_text(f"sample_time_s: 0.1\n{bad}\n")
        with pytest.raises(ConfigError, match=needle):
            load(p)
