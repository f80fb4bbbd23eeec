"""Why nonprehensile does not get its bounce from MuJoCo's solref (docs/physics.md).

Drops a 0.1 kg, 0.04 m ball on a fixed 0.02 m-thick disc in plain MuJoCo at the project's 2 ms step, for
several solref/solimp/margin settings, at 1, 2, 4 and 6 m/s with 5 arrival phases each, and prints the
range of the measured coefficient of restitution, the deepest sink of an 8 m/s ball, and the resting sink.
Run: python examples/contact_solref_sweep.py
"""

import mujoco
import numpy as np

XML = """<mujoco><option timestep="0.002" integrator="implicitfast">{flags}</option>
<worldbody><body name="tray" pos="0 0 1">
<geom name="tray" type="cylinder" pos="0 0 {zc}" size="0.15 {hh}"
 solref="{sr}" solimp="{si}" margin="{mg}" gap="{gp}"/></body>
<body name="ball" pos="0 0 1.5"><freejoint/><inertial pos="0 0 0" mass="0.1" diaginertia="6.4e-5 6.4e-5 6.4e-5"/>
<geom type="sphere" size="0.04" solref="{sr}" solimp="{si}" margin="{mg}" gap="{gp}"/></body></worldbody></mujoco>"""
R = 0.04


def drop(m, d, v, phase):
    mujoco.mj_resetData(m, d)
    d.qpos[2] = 1.0 + R + 0.05 + phase
    d.qvel[2] = -v
    vin = None
    minz = 10
    for _k in range(800):
        gap = d.qpos[2] - 1.0 - R
        vz = d.qvel[2]
        mujoco.mj_step(m, d)
        g2 = d.qpos[2] - 1.0 - R
        minz = min(minz, g2)
        if vin is None and g2 < 0.0005 and gap >= 0.0005:
            vin = -vz - 9.81 * 0.002  # speed right before contact step
        if vin is None and d.efc_force.size and np.abs(d.efc_force).sum() > 0 and gap > 0:
            vin = -vz
        if vin is not None and d.qvel[2] > 0 and g2 > 0.002:
            return d.qvel[2] / vin, -minz
        if d.qpos[2] < 0.5:
            return np.nan, -minz
    return 0.0, -minz


def run(sr, si, hh=0.01, mg=0.0, gp=0.0, refsafe=True):
    flags = "" if refsafe else '<flag refsafe="disable"/>'
    m = mujoco.MjModel.from_xml_string(XML.format(flags=flags, zc=-hh, hh=hh, sr=sr, si=si, mg=mg, gp=gp))
    d = mujoco.MjData(m)
    rows = []
    for v in (1, 2, 4, 6):
        cs = [drop(m, d, v, ph)[0] for ph in np.linspace(0, 0.016, 5)]
        rows.append((np.nanmin(cs), np.nanmax(cs)))
    sinks = [drop(m, d, 8.0, ph)[1] for ph in np.linspace(0, 0.016, 9)]
    mujoco.mj_resetData(m, d)
    d.qpos[2] = 1.0 + R + 0.001
    for _k in range(1000):
        mujoco.mj_step(m, d)
    rest = 1.0 + R - d.qpos[2]
    return " ".join(f"{a:.2f}-{b:.2f}" for a, b in rows), f"sink8 {1000 * max(sinks):.1f}mm rest {1000 * rest:.2f}mm"


for mg in (0.0, 0.02):
    for tc in (0.004, 0.006, 0.01):
        for z in (0.2, 0.35):
            for si in ("0.9 0.95 0.001", "0.99 0.995 0.001"):
                print(f"mg {mg} tc {tc} z {z} si {si}:", *run(f"{tc} {z}", si, hh=0.01, mg=mg, gp=mg, refsafe=False))
