"""Every shipped scenario loads on the dashboard (issue 18: new scenarios are shown, the dashboard is data-driven):
a real viser server and a real Zenoh session on loopback; the scene layout has each satellite, and a SatelliteState
published over Zenoh reaches the render step and is placed at that pose in the lab frame.
"""

from __future__ import annotations

import numpy as np
import pytest
import viser

from dashboard.app import Dashboard, Options
from services.interfaces.keys import Keys
from services.interfaces.messages import Pose, Quaternion, SatelliteState, Time, Twist, Vector3, Wrench
from services.interfaces.scenario import list_scenarios, load_scenario
from services.runtime.zenoh_bus import ZenohBus, ZenohOptions
from tests.support import free_port, wait_until


@pytest.mark.parametrize("name", list_scenarios())
def test_scenario_is_drawn_and_its_states_move_the_scene(name: str) -> None:
    keys = Keys("emu")
    port = free_port()
    bus = ZenohBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), keys, "dashboard", "dashboard")
    pub_bus = ZenohBus(ZenohOptions(listen=(), connect=(f"tcp/127.0.0.1:{port}",)), keys, "test", "pub",
                       watch_liveliness=False)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    app: Dashboard | None = None
    try:
        sc = load_scenario(name)
        app = Dashboard(server, bus, keys, name, sc.lab, Options(host="127.0.0.1", env_map=False))
        assert [s.sat_id for s in app.layout.satellites] == [s.id for s in sc.satellite]
        sat = sc.satellite[0]
        pos = [float(x) + d for x, d in zip(sat.position_m, (0.01, 0.02, 0.03), strict=True)]
        msg = SatelliteState(
            timestamp=Time.from_ns(1), sat_id=sat.id, scenario_time_s=1.0, run_state="running",
            pose=Pose(position=Vector3(*pos), orientation=Quaternion(*sat.orientation_xyzw)),
            twist=Twist(linear=Vector3(0, 0, 0), angular=Vector3(0, 0, 0)),
            applied_wrench=Wrench(force=Vector3(0, 0, 0), torque=Vector3(0, 0, 0)),
        )
        pub = pub_bus.publisher(keys.sat_state(sat.id))

        def shown() -> bool:
            pub.put(msg)
            app.step(send_plots=False, housekeeping=False)
            st = app.sat_latest.get(sat.id)
            return st is not None and st.pose.position.x == pos[0]

        wait_until(shown, 20, f"the dashboard to receive {sat.id}'s state")
        lab_pos = app.layout.lab_pose_of_R_pose(app.sat_latest[sat.id].pose).translation
        assert np.allclose(lab_pos, app.layout.lab_T_R.act(np.asarray(pos)), atol=1e-12)
    finally:
        if app is not None:
            app.close()
        server.stop()
        pub_bus.close()
        bus.close()
