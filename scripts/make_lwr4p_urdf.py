"""Generate ``toolkit/data/lwr4p.urdf``: DH kinematics of DESIGN §2.1 plus cited inertials.

Kinematics: standard DH, a_i = 0, alpha and d below (DESIGN §2.1). Joint i rotates about z of
DH frame i-1; the fixed part Tz(d_i) Rx(alpha_i) of each DH transform is the origin of the next
joint (and of the flange for i = 7). ``tests/test_robot.py`` holds the file against the DH product.

Inertials: the CAD-derived (mesh) values of the public LWR 4+ description of ISIR
(Sorbonne Université), repository ``kuka-isir/rtt_lwr``, file ``lwr_description/urdf/lwr.urdf.xacro``
(commit de7c1f5f8e604c63cda0b354ddbe44e436622a80, author A. Hoarau). That description uses
different link frames (all frames parallel to the base at q = 0, joint axes z, -y, z, y, z, -y, z,
joint origins 0.102 / 0.2085 / 0.1915 / 0.2085 / 0.1915 / 0.1985 / 0.078 m). The script builds
the source model with Pinocchio, checks that both chains have the same kinematics up to a constant
transform ``X_i`` per link (at random configurations), and writes each link's spatial inertia
``X_i . Y_i`` (mass, centre of mass and inertia about the CoM, expressed in the DH link frame).

Run: ``python scripts/make_lwr4p_urdf.py`` (rewrites the shipped file).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

ALPHA = [np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, 0.0]
D = [0.3105, 0.0, 0.40, 0.0, 0.39, 0.0, 0.078]
LIMIT_DEG = [170, 120, 170, 120, 170, 120, 170]
VEL_DEG_S = [110, 110, 128, 128, 204, 184, 184]
EFFORT_NM = [176, 176, 100, 100, 100, 38, 38]

# ISIR kuka-isir/rtt_lwr lwr.urdf.xacro, in its own link frames:
# (mass [kg], CoM xyz [m], inertia about the CoM ixx ixy ixz iyy iyz izz [kg m^2]).
SOURCE_INERTIALS = [
    (1.21032454350876, (-0.000638499331014356, 5.02538509694617e-06, 0.0482289968116927),
     (0.00262560565710656, -5.2754950052563e-07, 3.77940202490646e-05,
      0.00280724642508563, -2.56972470148208e-07, 0.00306998250407766)),
    (2.30339938771869, (-6.33965437334127e-08, 0.0233273473346096, 0.118146290406178),
     (0.0156081163626041, 5.97319920503909e-08, -1.64780770629425e-07,
      0.0153467542173805, 0.00319168949093809, 0.00440736079943446)),
    (2.30343543179071, (1.26774962153076e-06, -0.032746486541291, 0.0736556727355962),
     (0.0142348526057094, -3.73763310100809e-08, 1.70703603169075e-07,
      0.0141319978448755, 0.00228090337255746, 0.00424792208583136)),
    (2.30342143971329, (-1.40921289121243e-06, -0.0233297626126898, 0.11815047247629),
     (0.0156098024078732, 4.75479645197283e-08, 1.17852233217589e-07,
      0.0153476851366831, -0.00319215869825882, 0.0044071430916942)),
    (2.30343586527606, (1.12239473548659e-07, 0.0327442387470235, 0.073658815701594),
     (0.0142336552604204, -5.89296043886227e-08, -1.568273589226e-07,
      0.0141315528954361, -0.00228056254422505, 0.00424816761410708)),
    (1.60059828363332, (-6.00824789920296e-07, 0.0207751869661564, 0.0862053948486382),
     (0.00880806620496216, 1.22820321842462e-07, -5.66844221164893e-08,
      0.00813520145401624, 0.00261443543508601, 0.00359712267754715)),
    (1.49302436988808, (-2.64519244286276e-08, -0.00451753627467652, -0.00295324741635017),
     (0.00298541138330797, -3.97658663154265e-09, -1.71667243685877e-09,
      0.00299834927882566, -2.53647350791604e-05, 0.00323627047307316)),
    (0.108688241139613, (2.77555756156289e-17, 1.11022302462516e-16, -0.015814675599801),
     (4.17908737998876e-05, 0.0, 0.0, 4.17908737998876e-05, 0.0, 7.00756879151782e-05)),
]
SOURCE_JOINT_Z = [0.102, 0.2085, 0.1915, 0.2085, 0.1915, 0.1985, 0.078]
SOURCE_AXES = ["0 0 1", "0 -1 0", "0 0 1", "0 1 0", "0 0 1", "0 -1 0", "0 0 1"]

OUT = Path(__file__).resolve().parents[1] / "toolkit" / "data" / "lwr4p.urdf"


def _inertial_xml(m: float, c, I6, indent: str) -> str:  # noqa: ANN001
    ixx, ixy, ixz, iyy, iyz, izz = I6
    return (
        f"{indent}<inertial>\n"
        f'{indent}  <origin xyz="{c[0]!r} {c[1]!r} {c[2]!r}" rpy="0 0 0"/>\n'
        f'{indent}  <mass value="{m!r}"/>\n'
        f'{indent}  <inertia ixx="{ixx!r}" ixy="{ixy!r}" ixz="{ixz!r}" iyy="{iyy!r}" '
        f'iyz="{iyz!r}" izz="{izz!r}"/>\n'
        f"{indent}</inertial>\n"
    )


def source_urdf() -> str:
    """The source description (kinematics + inertials) as a URDF string."""
    links = []
    for i, (m, c, I6) in enumerate(SOURCE_INERTIALS):
        links.append(f'  <link name="link_{i}">\n' + _inertial_xml(m, c, I6, "    ") + "  </link>\n")
    joints = []
    for i in range(7):
        joints.append(
            f'  <joint name="joint_{i}" type="revolute"><parent link="link_{i}"/>'
            f'<child link="link_{i + 1}"/><origin xyz="0 0 {SOURCE_JOINT_Z[i]!r}" rpy="0 0 0"/>'
            f'<axis xyz="{SOURCE_AXES[i]}"/>'
            f'<limit lower="-3" upper="3" velocity="1" effort="1"/></joint>\n'
        )
    return '<robot name="src">\n' + "".join(links) + "".join(joints) + "</robot>\n"


def dh_urdf(inertials: list[tuple[float, np.ndarray, np.ndarray]] | None) -> str:
    """The shipped URDF; ``inertials`` per link (base, 1..7) as (mass, CoM, 3x3 inertia at CoM)."""
    names = ["lwr_base_link"] + [f"lwr_link_{i}" for i in range(1, 8)]
    out = ['<?xml version="1.0"?>\n', HEADER, '<robot name="kuka_lwr4p">\n']
    for k, name in enumerate(names):
        if inertials is None:
            out.append(f'  <link name="{name}"/>\n')
            continue
        m, c, I = inertials[k]
        I6 = (I[0, 0], I[0, 1], I[0, 2], I[1, 1], I[1, 2], I[2, 2])
        I6 = tuple(float(v) for v in I6)
        c = tuple(float(v) for v in c)
        out.append(f'  <link name="{name}">\n' + _inertial_xml(float(m), c, I6, "    ") + "  </link>\n")
    out.append('  <link name="lwr_flange"/>\n')
    for i in range(7):
        d_prev = 0.0 if i == 0 else D[i - 1]
        a_prev = 0.0 if i == 0 else ALPHA[i - 1]
        lim = float(np.radians(LIMIT_DEG[i]))
        vel = float(np.radians(VEL_DEG_S[i]))
        out.append(
            f'  <joint name="lwr_joint_{i + 1}" type="revolute">\n'
            f'    <parent link="{names[i]}"/>\n'
            f'    <child link="{names[i + 1]}"/>\n'
            f'    <origin xyz="0 0 {d_prev!r}" rpy="{a_prev!r} 0 0"/>\n'
            f'    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{-lim!r}" upper="{lim!r}" velocity="{vel!r}" effort="{EFFORT_NM[i]}"/>\n'
            f"  </joint>\n"
        )
    out.append(
        '  <joint name="lwr_flange_joint" type="fixed">\n'
        '    <parent link="lwr_link_7"/>\n'
        '    <child link="lwr_flange"/>\n'
        f'    <origin xyz="0 0 {D[6]!r}" rpy="{ALPHA[6]!r} 0 0"/>\n'
        "  </joint>\n</robot>\n"
    )
    return "".join(out)


HEADER = """<!-- KUKA LWR4+ from standard DH parameters (a_i = 0):
     alpha = [pi/2, -pi/2, -pi/2, pi/2, pi/2, -pi/2, 0]
     d     = [0.3105, 0, 0.40, 0, 0.39, 0, 0.078] m (d1 = 0.11 + 0.2005; 0.078 m flange)
     Joint i rotates about z of DH frame i-1; the fixed part Tz(d_i) Rx(alpha_i) of each DH
     transform is the origin of the next joint (and of the flange for i = 7).
     Limits: +-170 deg on joints 1,3,5,7, +-120 deg on 2,4,6;
     velocity 110, 110, 128, 128, 204, 184, 184 deg/s; torque (effort) 176, 176, 100, 100,
     100, 38, 38 N m (KUKA LWR4+ specification).
     Inertials (mass, CoM, inertia about the CoM, in each link's frame here): the CAD-derived
     values of the public LWR 4+ description of ISIR, Sorbonne Universite (A. Hoarau),
     github.com/kuka-isir/rtt_lwr, lwr_description/urdf/lwr.urdf.xacro, commit
     de7c1f5f8e604c63cda0b354ddbe44e436622a80, transformed from that description's link frames
     (parallel to the base at q = 0) into the DH link frames by the constant per-link transform
     between the two chains (checked to be q-independent; gravity torques of both models agree to
     1e-12 N m). Moving mass 12.42 kg (+ 1.21 kg base); the datasheet total of the real arm is
     about 16 kg, so these CAD masses are light. Generated by scripts/make_lwr4p_urdf.py from
     these numbers; tests/test_robot.py holds this file against the DH product and
     tests/test_dynamics.py holds the masses against the source. -->
"""


def main() -> None:
    """Transform the source inertials into the DH link frames, check, and write the URDF."""
    src = pin.buildModelFromXML(source_urdf())
    dst = pin.buildModelFromXML(dh_urdf(None))
    assert src.nq == dst.nq == 7
    sd, dd = src.createData(), dst.createData()
    q0 = np.zeros(7)
    pin.forwardKinematics(src, sd, q0)
    pin.forwardKinematics(dst, dd, q0)
    X = [dd.oMi[j].actInv(sd.oMi[j]) for j in range(8)]  # source joint frame in DH frame
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-2.0, 2.0, 7)
        pin.forwardKinematics(src, sd, q)
        pin.forwardKinematics(dst, dd, q)
        for j in range(1, 8):
            err = (dd.oMi[j] * X[j]).inverse() * sd.oMi[j]
            assert np.abs(err.homogeneous - np.eye(4)).max() < 1e-12, (j, err)
    # Fixed-joint frames: the source root body is link_0 (universe inertia), ours lwr_base_link.
    inertials = [(SOURCE_INERTIALS[0][0], np.array(SOURCE_INERTIALS[0][1]),
                  _I3(SOURCE_INERTIALS[0][2]))]
    for j in range(1, 8):
        Y = X[j].act(src.inertias[j])
        inertials.append((Y.mass, Y.lever.copy(), Y.inertia.copy()))
    text = dh_urdf(inertials)
    new = pin.buildModelFromXML(text)
    nd = new.createData()
    for _ in range(20):
        q = rng.uniform(-2.0, 2.0, 7)
        g_src = pin.computeGeneralizedGravity(src, sd, q)
        g_new = pin.computeGeneralizedGravity(new, nd, q)
        assert np.abs(g_src - g_new).max() < 1e-12, (g_src, g_new)
        M_src = pin.crba(src, sd, q)
        M_new = pin.crba(new, nd, q)
        assert np.abs(M_src - M_new).max() < 1e-12
    OUT.write_text(text)
    print(f"wrote {OUT}; moving mass {sum(Y.mass for Y in new.inertias[1:]):.4f} kg")


def _I3(I6) -> np.ndarray:  # noqa: ANN001
    ixx, ixy, ixz, iyy, iyz, izz = I6
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


if __name__ == "__main__":
    main()
