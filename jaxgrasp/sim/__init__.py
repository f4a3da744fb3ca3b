"""Physics simulation in MuJoCo MJX: validation of force tables and simulated field trials."""

import contextlib
import io


def import_mjx():
    """``mujoco.mjx``, without the two lines its optional Warp backend prints to stdout when Warp is not
    installed (jaxgrasp uses the JAX backend); anything else it prints passes through."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx
    for line in buf.getvalue().splitlines():
        if "import warp" not in line and "import mujoco_warp" not in line:
            print(line)
    return mjx
