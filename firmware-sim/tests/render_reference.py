"""MuJoCo's own renderer (the Python package, EGL) on a state the Rust test renders too.

Usage: render_reference.py MODEL.xml STATE.json WIDTH HEIGHT OUT.rgb
STATE.json holds {"qpos": [...]}; the camera is the model's `track` camera if it has one,
else MuJoCo's default free camera, as firmware-sim's SceneRenderer chooses. OUT.rgb gets the
raw RGB rows, top first.
"""
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402

xml, state, width, height, out = sys.argv[1:6]
model = mujoco.MjModel.from_xml_path(xml)
data = mujoco.MjData(model)
data.qpos[:] = json.load(open(state))["qpos"]
mujoco.mj_forward(model, data)
renderer = mujoco.Renderer(model, int(height), int(width))
track = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track")
renderer.update_scene(data, camera=track if track >= 0 else -1)
open(out, "wb").write(renderer.render().tobytes())
renderer.close()
