"""What a restarted kinect-capture spends before it publishes (issue 17: 5.35 s, of which
2.2 s were imports): the service and the simulated rig, stepped, import no scipy (1.9 s
of the 2.2)."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize(
    "module", ["fusionkit_services.kinect_capture.service", "fusionkit.sim.rig"]
)
def test_the_capture_service_and_the_simulated_rig_import_no_scipy(module):
    code = (
        f"import sys, {module}, fusionkit.sim.rig as r; "
        "r.RigSimulator(r.default_rig(n_sensors=2)).step(0.2); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == "[]", out.stdout
