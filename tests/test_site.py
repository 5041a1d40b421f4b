"""Site files for real robots: what the mission may know beforehand, checked at load."""

from __future__ import annotations

import pytest

from app.sim.scenario import load_scenario
from app.site import load_site
from pipeline.params import ParamError

GOOD = """
[site]
name = "lab"
area = [4.0, 3.0]
uav_start = [0.3, 0.2]
survey_height_m = 1.5
[[ugv]]
name = "tb3_0"
marker_id = 3
[[ugv]]
name = "tb3_1"
marker_id = 7
"""


def test_a_site_file_gives_the_area_the_ugvs_and_the_survey(tmp_path):
    p = tmp_path / "lab.toml"
    p.write_text(GOOD)
    site = load_site(p)
    assert site.name == "lab" and site.area == (4.0, 3.0) and site.uav_start == (0.3, 0.2)
    assert site.marker_ids == {3: "tb3_0", 7: "tb3_1"} and site.survey_height_m == 1.5
    assert "uav.height_m=1.5" in site.config_overrides()


@pytest.mark.parametrize("text, key", [
    (GOOD.replace("area = [4.0, 3.0]", "area = [4000.0, 3.0]"), "site.area"),
    (GOOD.replace("marker_id = 7", "marker_id = 3"), "ugv"),
    (GOOD.replace('name = "tb3_1"', 'name = "tb3_0"'), "ugv"),
    (GOOD.replace("area = [4.0, 3.0]\n", ""), "ros2.site"),
    ("[site\n", "ros2.site"),
])
def test_a_bad_site_file_is_refused_naming_what_is_wrong(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ParamError) as err:
        load_site(p)
    assert err.value.key == key
    with pytest.raises(ParamError, match="readable"):
        load_site(tmp_path / "missing.toml")


def test_a_scenario_tells_the_mission_its_site_and_nothing_true():
    s = load_scenario("full_two_ugvs")
    site = s.site()
    assert site.area == s.arena.size and site.marker_ids == {u.marker_id: u.name for u in s.ugvs}
    assert not any(hasattr(site, k) for k in ("obstacles", "walls", "pose", "ugv_poses"))
