"""VMC protocol output: bundles a VMC receiver reads, and the service sending them."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest

from replay_tools.synth import make_case
from service import osc_codec
from service import protocol as P
from service.vmc import BONE_ADDRESS, ROOT_ADDRESS, VmcEncoder
from solver.axes import convert_poses
from solver.calibrate import fit_skeleton
from solver.humanoid import map_humanoid
from solver.ik import solve_take
from solver.rotations import matrix_from_quat
from tests.service.test_server import Client, config, running

pytestmark = [pytest.mark.filterwarnings("ignore::RuntimeWarning")]

UNITY = np.array([[1.0, 0, 0], [0, 0, 1], [0, 1, 0]])  # native -> Unity (x, z, y)


@pytest.fixture(scope="module")
def fitted():  # type: ignore[no-untyped-def]
    synth = make_case("human", seed=0, duration=20)
    skel = fit_skeleton(synth.take.markers, synth.take.rate, synth.take.labels)
    return synth, skel


def _pose(poses, k: int) -> P.Pose:  # type: ignore[no-untyped-def]
    return P.Pose(
        frame=k,
        t_src=int(poses.time[k] * 1e9),
        skel="s",
        sver=1,
        pos=poses.body_positions[k].astype(np.float32),
        rot=poses.local_rotations[k].astype(np.float32),
        wrot=poses.body_rotations[k].astype(np.float32),
        joints=poses.joint_positions[k].astype(np.float32),
        err=np.nan_to_num(poses.err[k]).astype(np.float32),
    )


def _read(dgrams: list[bytes]) -> dict[str, list]:  # type: ignore[type-arg]
    out: dict[str, list] = {}  # type: ignore[type-arg]
    for d in dgrams:
        for address, args in osc_codec.parse_packet(d):
            if address == BONE_ADDRESS:
                out[args[0]] = args[1:]
            else:
                out[address] = args
    return out


def test_a_receiver_composing_the_bones_gets_the_true_limb_directions(fitted) -> None:  # type: ignore[no-untyped-def]
    """Read back as a VMC receiver does (Unity axes, local rotations down the humanoid
    hierarchy from a T-pose), the knee-to-ankle and elbow-to-wrist bones point along the
    generator's true joint centres; each datagram stays under 1400 bytes."""
    synth, skel = fitted
    hm = map_humanoid(skel)
    enc = VmcEncoder(skel, hm)
    poses = solve_take(skel, synth.take.markers[::60], synth.take.labels, rate=2.0)
    names = list(synth.truth.joints)
    jc = synth.truth.joint_centres[::60]
    errs = []
    for k in range(len(poses.frame)):
        dgrams = enc.encode(_pose(poses, k))
        assert dgrams and all(len(d) <= osc_codec.MAX_BUNDLE_BYTES for d in dgrams)
        got = _read(dgrams)
        assert got[ROOT_ADDRESS][0] == "root" and got["/VMC/Ext/OK"] == [1]
        world: dict[str, np.ndarray] = {}
        for role in hm.order:  # parents first
            q = np.array(got[role][3:7], np.float64)
            local = matrix_from_quat(q / np.linalg.norm(q))
            p = hm.parents[role]
            world[role] = local if p is None else world[p] @ local
        for role, a, b, tdir in (
            ("LeftLowerLeg", "knee_l", "ankle_l", (0, -1, 0)),
            ("RightLowerArm", "elbow_r", "wrist_r", (1, 0, 0)),
            ("LeftLowerArm", "elbow_l", "wrist_l", (-1, 0, 0)),
        ):
            true = UNITY @ (jc[k, names.index(b)] - jc[k, names.index(a)])
            d = world[role] @ np.array(tdir, np.float64)  # T-pose direction in Unity axes
            cos = float(d @ true / np.linalg.norm(true))
            errs.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    assert np.median(errs) < 3.0 and np.max(errs) < 10.0, np.max(errs)
    # hips where the performer is, in Unity axes
    hips = skel.body_index[hm.roles["Hips"]]
    np.testing.assert_allclose(got["Hips"][:3], UNITY @ poses.body_positions[-1, hips], atol=1e-5)


def test_poses_in_another_axis_preset_give_the_same_vmc(fitted) -> None:  # type: ignore[no-untyped-def]
    """VMC is Unity's frame whatever ``--axes`` the other outputs use."""
    synth, skel = fitted
    hm = map_humanoid(skel)
    poses = solve_take(skel, synth.take.markers[600:603], synth.take.labels)
    native = VmcEncoder(skel, hm, "native").encode(_pose(poses, 1))
    unreal = VmcEncoder(skel, hm, "unreal").encode(_pose(convert_poses(poses, "unreal"), 1))
    a, b = _read(native), _read(unreal)
    for role in hm.order:
        np.testing.assert_allclose(a[role], b[role], atol=2e-4)


def test_service_sends_vmc_at_its_rate_and_says_when_it_cannot(fitted, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Real UDP on loopback: a humanoid skeleton loaded, frames pushed at 120 Hz; VMC
    bundles arrive at about ``vmc_hz``. A rod chain loaded next sends none, with a
    warning event naming why."""
    synth, skel = fitted
    path = tmp_path / "human.json"
    skel.save(path)
    chain = make_case("chain", seed=0, duration=15)
    chain_path = tmp_path / "chain.json"
    fit_skeleton(chain.take.markers, chain.take.rate, chain.take.labels).save(chain_path)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    target = f"127.0.0.1:{rx.getsockname()[1]}"

    async def main() -> None:
        import zmq.asyncio

        async with running(config(vmc_out=[target], vmc_hz=30.0)) as server:
            c = Client(server)
            ctx = zmq.asyncio.Context()
            push = ctx.socket(zmq.PUSH)
            push.connect(server.endpoints["zmq_pull"])
            try:
                assert (await c.command("load", path=str(path))).ok
                xyz = synth.take.markers.astype(np.float32)
                clock = asyncio.get_running_loop().time
                t0 = clock()
                for k in range(120):  # one second at 120 Hz
                    m = P.Markers(frame=k, t_src=k * 8_333_333, ids=synth.take.labels, xyz=xyz[k])
                    await push.send_multipart([P.topic("default", "markers").encode(), P.encode(m)])
                    await asyncio.sleep(
                        max(0.0, t0 + (k + 1) / 120 - asyncio.get_running_loop().time())
                    )
                await asyncio.sleep(0.3)
                roots = 0
                bones: set[str] = set()
                while True:
                    try:
                        d = await asyncio.to_thread(rx.recv, 65536)
                    except TimeoutError:
                        break
                    for address, args in osc_codec.parse_packet(d):
                        roots += address == ROOT_ADDRESS
                        if address == BONE_ADDRESS:
                            bones.add(args[0])
                assert {"Hips", "LeftUpperLeg", "RightHand", "Head"} <= bones
                assert 15 <= roots <= 45, roots  # 30 Hz over about a second, not 120
                assert (await c.command("load", path=str(chain_path))).ok
                ev = None
                for k in range(120, 140):
                    cxyz = chain.take.markers[k].astype(np.float32)
                    m = P.Markers(frame=k, t_src=k * 8_333_333, ids=chain.take.labels, xyz=cxyz)
                    await push.send_multipart([P.topic("default", "markers").encode(), P.encode(m)])
                    await asyncio.sleep(1 / 60)
                for _ in range(50):
                    msg = await c.next("event")
                    if msg.event == "warning" and "VMC" in msg.message:
                        ev = msg
                        break
                assert ev is not None and "humanoid" in ev.message
                with pytest.raises(TimeoutError):
                    while True:  # nothing more arrives for the chain
                        d = await asyncio.to_thread(rx.recv, 65536)
                        assert all(a != BONE_ADDRESS for a, _ in osc_codec.parse_packet(d))
            finally:
                push.close(0)
                ctx.term()
                c.close()

    try:
        asyncio.run(main())
    finally:
        rx.close()


def test_vmc_settings_are_read_and_checked() -> None:
    from service.config import ConfigError, load_config

    cfg = load_config(None, {"vmc_out": "127.0.0.1:39539", "vmc_hz": 50})
    assert cfg.vmc_out == (("127.0.0.1", 39539),) and cfg.vmc_hz == 50.0
    assert load_config(None, {}).vmc_out == ()
    with pytest.raises(ConfigError, match="vmc_hz"):
        load_config(None, {"vmc_hz": 0})
    with pytest.raises(ConfigError, match="vmc_out"):
        load_config(None, {"vmc_out": ["nohost"]})
