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
