"""
The installed ``player`` executable, observed from another process.

The player replays a bag made by ``make-bag``; the observer (test/ros/observer_player.py, its own
process) records /ship/state, /ship/rudder, /ship/odom, /clock and the raw topics. What arrives
must equal ``ship-ident extract`` of the same bag (the core, run here), converted to REP 103 here
independently of ship_ident.ros.conversions; bad fixes must not come out; a bad bag is exit 2.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ros_testing import installed_env, ros_env
from ship_ident.bagio.estimate import NS, extract
from ship_ident.bagio.write import write_messages
from ship_ident.commands.make_bag import make_bag

HERE = Path(__file__).resolve().parent
T0_NS = 1_700_000_000 * NS


def _play(ros_executable, install, tmp_path, bag, count, params=None, timeout=40.0):
    out = tmp_path / 'observed.json'
    args = [
        str(ros_executable('player')),
        '--ros-args',
        '-p',
        f'bag_path:={bag}',
        '-p',
        # the observer's start-up and discovery take seconds on a loaded machine
        'wait_for_subscribers_s:=45.0',
        '-p',
        'log_period_s:=0.0',
    ]
    for k, v in (params or {}).items():
        args += ['-p', f'{k}:={v}']
    # the observer's output goes to a file, not a pipe nobody reads while the player runs (a
    # full pipe would block the observer)
    with open(tmp_path / 'observer.log', 'w') as obs_log:
        obs = subprocess.Popen(
            [
                sys.executable,
                str(HERE / 'observer_player.py'),
                str(out),
                '--count',
                str(count),
                '--timeout',
                str(timeout),
            ],
            cwd=tmp_path,
            env=ros_env(),
            stdout=obs_log,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            pl = subprocess.run(
                args,
                cwd=tmp_path,
                env=installed_env(install),
                capture_output=True,
                text=True,
                timeout=timeout + 60,
            )
            try:
                # the observer stops by itself: its --timeout, then at most 10 s of draining,
                # plus its start-up (seconds on a loaded machine)
                obs.wait(timeout=timeout + 40)
            except subprocess.TimeoutExpired:
                pass
        finally:
            if obs.poll() is None:
                obs.kill()
                obs.wait()
    o_text = (tmp_path / 'observer.log').read_text()
    assert pl.returncode == 0, pl.stdout + pl.stderr
    assert obs.returncode == 0, f'observer exit {obs.returncode}: {o_text}\n{pl.stderr}'
    return pl, json.loads(out.read_text())


def _ns(sec, nsec):
    return int(sec) * NS + int(nsec)


@pytest.fixture(scope='module')
def bag30(tmp_path_factory):
    d = tmp_path_factory.mktemp('bags')
    path, truth, _ = make_bag('usv', 'zigzag', 15.0, None, 30.0, 4, str(d / 'zz30'))
    return path


def _check_equals_extract(rec, res, shift_ns=0):
    tr = res.traj
    st, od = rec['state'], rec['odom']
    assert len(st) == len(tr) == len(od) == len(rec['rudder'])
    assert [_ns(m[0], m[1]) for m in st] == [int(g) + shift_ns for g in res.grid_ns]
    assert {m[2] for m in st} == {'base_link'}
    assert np.allclose([m[3] for m in st], tr.u, rtol=0, atol=1e-12)  # linear.x = u
    assert np.allclose([m[4] for m in st], -tr.v, rtol=0, atol=1e-12)  # linear.y = -v
    assert np.allclose([m[8] for m in st], -tr.r, rtol=0, atol=1e-12)  # angular.z = -r
    assert np.allclose(rec['rudder'], tr.delta, rtol=0, atol=1e-12)
    assert {(m[2], m[3]) for m in od} == {('odom', 'base_link')}
    assert np.allclose([m[4] for m in od], tr.y, atol=1e-9)  # x East
    assert np.allclose([m[5] for m in od], tr.x, atol=1e-9)  # y North
    yaw = np.array([2 * math.atan2(m[9], m[10]) for m in od])
    d = yaw - (math.pi / 2 - tr.psi)
    assert np.allclose(np.arctan2(np.sin(d), np.cos(d)), 0.0, atol=1e-9)
    assert [_ns(m[0], m[1]) for m in od] == [_ns(m[0], m[1]) for m in st]


def test_player_state_matches_extract(ros_executable, colcon_install, tmp_path, bag30):
    res = extract(bag30)
    pl, rec = _play(ros_executable, colcon_install, tmp_path, bag30, len(res.traj), {'rate': 20.0})
    _check_equals_extract(rec, res)
    # raw topics republished: every message of this clean bag, on the bag's timeline
    assert len(rec['fix']) == res.counts['gps'] and len(rec['imu']) == res.counts['imu']
    assert len(rec['raw_rudder']) == res.counts['rudder']
    # /clock: increasing, on the bag's clock, reaching the last sample
    ck = [_ns(*c) for c in rec['clock']]
    assert all(b > a for a, b in zip(ck, ck[1:]))
    assert ck[-1] >= int(res.grid_ns[-1]) and ck[0] >= T0_NS
    assert 'replaying' in pl.stderr + pl.stdout


def test_player_fast_causal_zero_origin(ros_executable, colcon_install, tmp_path, bag30):
    """
    Play as fast as possible, causal, from a zero origin.

    Rate 0 (as fast as the consumer keeps up), the causal filter, stamps from zero: still exactly
    the core's causal estimate (published from the first fix: no start-up hold on this 30 s bag).
    """
    from ship_ident.bagio.read import ExtractSettings

    res = extract(bag30, ExtractSettings(startup_s=0.0), causal=True)
    _, rec = _play(
        ros_executable,
        colcon_install,
        tmp_path,
        bag30,
        len(res.traj),
        {
            'rate': 0.0,
            'causal': True,
            'time_origin': 'zero',
            'republish_raw': False,
            'startup_s': 0.0,
        },
    )
    _check_equals_extract(rec, res, shift_ns=-res.t_origin_ns)
    assert not rec['fix'] and not rec['imu']
    assert _ns(*rec['state'][0][:2]) == 0


def test_player_publishes_nothing_from_bad_fixes(ros_executable, colcon_install, tmp_path, bag30):
    # rebuild the bag's messages with a NO_FIX stretch (10-16 s) and a few NaN/jump fixes
    from ship_ident.bagio.sensors import SensorConfig, simulate_sensors
    from ship_ident.bagio.write import sensor_messages
    from ship_ident.maneuvers import simulate

    msgs = sensor_messages(
        simulate_sensors(
            simulate('usv', 'zigzag', 15.0, rate_hz=50.0, duration_s=30.0), SensorConfig(), seed=4
        )
    )
    bad_stamps = set()
    for k, m in enumerate(m for m in msgs if m.topic == '/gps/fix'):
        t = (m.values['stamp_ns'] - T0_NS) / NS
        if 10.0 <= t < 16.0:
            m.values['status'] = -1
        elif k % 29 == 3:
            m.values['latitude'] = math.nan
        elif k % 31 == 9:
            m.values['latitude'] += 0.02
        else:
            continue
        bad_stamps.add(m.values['stamp_ns'])
    bag = write_messages(tmp_path / 'bad', msgs)
    res = extract(bag)
    assert res.rejected['gps: NO_FIX'] == 30 and res.rejected['gps: impossible jump'] > 0
    _, rec = _play(ros_executable, colcon_install, tmp_path, bag, len(res.traj), {'rate': 20.0})
    _check_equals_extract(rec, res)
    fixes = rec['fix']
    assert len(fixes) == 151 - len(bad_stamps)
    assert not any(_ns(f[0], f[1]) in bad_stamps for f in fixes)
    assert all(f[2] >= 0 and math.isfinite(f[3]) for f in fixes)
    t = np.array([(_ns(m[0], m[1]) - T0_NS) / NS for m in rec['state']])
    assert not np.any((t > 10.2) & (t < 15.8))


def test_player_bad_bag_exit_2(ros_executable, colcon_install, tmp_path, bag30):
    trunc = tmp_path / 'trunc.mcap'
    src = [os.path.join(bag30, f) for f in os.listdir(bag30) if f.endswith('.mcap')][0]
    data = Path(src).read_bytes()
    trunc.write_bytes(data[: len(data) // 2])
    env = installed_env(colcon_install)
    for bag, words in ((trunc, 'truncated or corrupt'), (tmp_path / 'none', 'no such bag')):
        p = subprocess.run(
            [str(ros_executable('player')), '--ros-args', '-p', f'bag_path:={bag}'],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert p.returncode == 2, p.stdout + p.stderr
        assert f'player: error: {bag}: ' in p.stderr and words in p.stderr
        assert 'Traceback' not in p.stderr
    p = subprocess.run(
        [
            str(ros_executable('player')),
            '--ros-args',
            '-p',
            f'bag_path:={bag30}',
            '-p',
            'rudder_unit:=grad',
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2 and "rudder_unit" in p.stderr and 'Traceback' not in p.stderr


def test_player_refuses_bad_topic_names_and_malformed_ros_args(
    ros_executable, colcon_install, tmp_path, bag30
):
    env = installed_env(colcon_install)
    for arg, name in (
        ('gps_topic:=/gps//fix', 'gps_topic'),
        ('imu_topic:=imu/data', 'imu_topic'),
        ('rudder_topic:=/rud der', 'rudder_topic'),
        ("rudder_joint:=''", 'rudder_joint'),
    ):
        p = subprocess.run(
            [str(ros_executable('player')), '--ros-args', '-p', f'bag_path:={bag30}', '-p', arg],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and 'Traceback' not in p.stderr, p.stderr
        assert len(lines) == 1 and lines[0].startswith(
            f"player: error: parameter '{name}'"
        ), p.stderr
    p = subprocess.run(
        [str(ros_executable('player')), '--ros-args', '-p', 'bag_path'],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    ours = [
        ln for ln in p.stderr.splitlines() if ln.strip() and '[rcl]' not in ln
    ]  # rcl logs its own line
    assert p.returncode == 2 and 'Traceback' not in p.stderr, p.stderr
    assert len(ours) == 1 and ours[0].startswith('player: error: invalid ROS arguments'), p.stderr


def test_player_signals_at_any_moment_stop_cleanly(
    ros_executable, colcon_install, tmp_path, bag30
):
    """
    Stop cleanly on a signal at any moment.

    SIGINT or SIGTERM while the player imports, reads the bag, waits for subscribers or replays:
    status 0, no traceback. (Not tried: the first ~0.1 s, the interpreter's start and the imports
    of the setuptools console script before any ship_ident code runs; a signal there is Python's
    default.)
    """
    import signal
    import time

    env = installed_env(colcon_install)
    fails = []
    for k, delay in enumerate((0.3, 0.5, 0.8, 1.2, 1.8, 2.6, 3.5, 5.0)):
        sig = (signal.SIGINT, signal.SIGTERM)[k % 2]
        args = [
            str(ros_executable('player')),
            '--ros-args',
            '-p',
            f'bag_path:={bag30}',
            '-p',
            'log_period_s:=0.0',
        ]
        args += (
            ['-p', 'wait_for_subscribers_s:=60.0']
            if k % 4 < 2
            else ['-p', 'rate:=1.0', '-p', 'loop:=true']
        )
        p = subprocess.Popen(
            args, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        time.sleep(delay)
        p.send_signal(sig)
        try:
            out, err = p.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
        if p.returncode != 0 or 'Traceback' in err:
            fails.append(f'{sig.name} after {delay} s: rc {p.returncode}\n{err[-1500:]}')
    assert not fails, '\n\n'.join(fails)


def test_player_with_installed_params_file(ros_executable, colcon_install, tmp_path, bag30):
    cfg = colcon_install / 'ship_ident' / 'share' / 'ship_ident' / 'config' / 'player.yaml'
    assert cfg.is_file()
    p = subprocess.run(
        [
            str(ros_executable('player')),
            '--ros-args',
            '--params-file',
            str(cfg),
            '-p',
            f'bag_path:={bag30}',
            '-p',
            'rate:=1000.0',
            '-p',
            'start_offset_s:=20.0',
        ],
        cwd=tmp_path,
        env=installed_env(colcon_install),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    assert 'published 101 estimated samples' in p.stdout + p.stderr  # 20.0 .. 30.0 s at 10 Hz


def test_player_loops_with_increasing_stamps(ros_executable, colcon_install, tmp_path, bag30):
    import signal

    res = extract(bag30)
    first = int(np.searchsorted(res.grid_ns, T0_NS + 20 * NS))
    per_pass = len(res.grid_ns) - first  # 20.0 .. 30.0 s: 101 samples
    out = tmp_path / 'observed.json'
    obs = subprocess.Popen(
        [
            sys.executable,
            str(HERE / 'observer_player.py'),
            str(out),
            '--count',
            str(2 * per_pass + 10),
            '--timeout',
            '40',
        ],
        cwd=tmp_path,
        env=ros_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    pl = subprocess.Popen(
        [
            str(ros_executable('player')),
            '--ros-args',
            '-p',
            f'bag_path:={bag30}',
            '-p',
            'wait_for_subscribers_s:=20.0',
            '-p',
            'rate:=50.0',
            '-p',
            'loop:=true',
            '-p',
            'start_offset_s:=20.0',
            '-p',
            'log_period_s:=0.0',
        ],
        cwd=tmp_path,
        env=installed_env(colcon_install),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        o_out, o_err = obs.communicate(timeout=60)
        assert obs.returncode == 0, o_out + o_err
        assert pl.poll() is None, 'the looping player stopped by itself'
        pl.send_signal(signal.SIGINT)
        p_out, p_err = pl.communicate(timeout=20)
    finally:
        for p in (obs, pl):
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert pl.returncode == 0 and 'Traceback' not in p_err, p_err
    rec = json.loads(out.read_text())
    st = np.array([_ns(m[0], m[1]) for m in rec['state']])
    assert np.all(np.diff(st) > 0)
    one = res.grid_ns[first:]
    assert np.array_equal(st[:per_pass], one)
    shift = st[per_pass] - st[0]
    assert (
        shift % (NS // 10) == 0 and shift >= (one[-1] - one[0]) + NS
    )  # on the grid, 1 s gap at least
    assert np.array_equal(st[per_pass: 2 * per_pass], one + shift)
    u = np.array([m[3] for m in rec['state']])
    assert np.array_equal(u[:per_pass], u[per_pass: 2 * per_pass])
    ck = [_ns(*c) for c in rec['clock']]
    assert all(b > a for a, b in zip(ck, ck[1:]))


def test_player_identifier_chain_learns(ros_executable, colcon_install, tmp_path):
    """
    Check that the player -> identifier chain learns.

    The installed player replays the 15/15 training bag (looping, 5x real time) into the installed
    identifier; from a third process, /diagnostics must show the agent's window RMSE below
    persistence's (skill > 0) over at least 200 transitions.
    """
    import signal

    bag = Path(__file__).resolve().parents[2] / 'bags' / 'usv_zigzag15_train'
    out = tmp_path / 'diag.json'
    env = installed_env(colcon_install)
    obs = subprocess.Popen(
        [
            sys.executable,
            str(HERE / 'observer_player_identifier.py'),
            str(out),
            '--timeout',
            '100',
            '--min-n',
            '200',
        ],
        cwd=tmp_path,
        env=ros_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ident = subprocess.Popen(
        [str(ros_executable('identifier'))],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    player = subprocess.Popen(
        [
            str(ros_executable('player')),
            '--ros-args',
            '-p',
            f'bag_path:={bag}',
            '-p',
            'rate:=5.0',
            '-p',
            'loop:=true',
            '-p',
            'wait_for_subscribers_s:=30.0',
            '-p',
            'log_period_s:=0.0',
        ],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    procs = (player, ident, obs)
    try:
        o_out, o_err = obs.communicate(timeout=130)
        for p in (player, ident):
            assert p.poll() is None, f'{p.args[0]} stopped early: ' + p.communicate()[1][-3000:]
            p.send_signal(signal.SIGINT)
        errs = [p.communicate(timeout=30)[1] for p in (player, ident)]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    rec = json.loads(out.read_text())
    last = rec['diagnostics'][-1] if rec['diagnostics'] else {}
    assert (
        obs.returncode == 0
    ), f'the agent did not beat persistence: last diagnostics {last}\n{o_err}\n{errs}'
    d = rec['learned']
    agent = d['agent']
    assert float(d[f'{agent}.skill']) > 0 and float(d[f'{agent}.n']) >= 200
    rmse = float(d[f'{agent}.rmse.mean_norm'])
    print(
        f'\n{agent}: window RMSE {rmse:.4g} (normalised), '
        f'persistence {rmse / (1 - float(d[f"{agent}.skill"])):.4g}, '
        f'skill {float(d[f"{agent}.skill"]):.3f} over {d[f"{agent}.n"]} transitions '
        f'after {d["transitions"]}; '
        f'rls skill {d.get("rls.skill")}'
    )
    for e in errs:
        assert 'Traceback' not in e, e


@pytest.mark.parametrize(
    'storage,name', [('mcap', 'b2'), ('ros1', 'b.bag'), ('mcap-file', 'b.mcap')]
)
def test_raw_messages_convert_to_rclpy(tmp_path, storage, name):
    """
    Convert raw messages to rclpy messages.

    What the player republishes: each container's messages (ROS 1 headers with seq included) as
    rclpy messages with equal fields (no DDS needed).
    """
    from ship_ident.bagio.read import open_bag
    from ship_ident.bagio.sensors import SensorConfig, simulate_sensors
    from ship_ident.bagio.write import sensor_messages
    from ship_ident.maneuvers import simulate
    from ship_ident.ros.player_node import _msg_class, to_ros

    msgs = sensor_messages(
        simulate_sensors(
            simulate('usv', 'zigzag', 15.0, rate_hz=50.0, duration_s=2.0), SensorConfig(), seed=1
        ),
        rudder_type='jointstate',
    )
    bag = write_messages(tmp_path / name, msgs, storage=storage)
    seen = set()
    with open_bag(bag) as b:
        for m in b.iter_messages(list(b.topics())):
            ros = to_ros(m.msg, _msg_class(m.msgtype))
            seen.add(type(ros).__name__)
            assert ros.header.stamp.sec == m.msg.header.stamp.sec
            assert ros.header.stamp.nanosec == m.msg.header.stamp.nanosec
            if m.msgtype.endswith('NavSatFix'):
                assert ros.latitude == m.msg.latitude and ros.status.status == m.msg.status.status
                assert list(ros.position_covariance) == list(m.msg.position_covariance)
            elif m.msgtype.endswith('Imu'):
                assert (
                    ros.orientation.z == m.msg.orientation.z
                    and ros.angular_velocity.z == m.msg.angular_velocity.z
                )
                assert list(ros.linear_acceleration_covariance) == list(
                    m.msg.linear_acceleration_covariance
                )
            else:
                assert list(ros.name) == ['rudder'] and list(ros.position) == list(m.msg.position)
    assert seen == {'NavSatFix', 'Imu', 'JointState'}


def test_config_player_yaml_lists_every_parameter_with_its_default():
    import yaml
    from ship_ident.ros.player_node import PARAMETERS

    cfg = yaml.safe_load(
        (Path(__file__).resolve().parents[2] / 'config' / 'player.yaml').read_text()
    )
    values = cfg['player']['ros__parameters']
    assert set(values) == {s.name for s in PARAMETERS}
    for s in PARAMETERS:
        assert values[s.name] == s.default and type(values[s.name]) is type(s.default), s.name


def test_player_causal_with_gps_velocity(
    ros_executable, colcon_install, tmp_path, tmp_path_factory
):
    """With gps_velocity_topic the player's causal estimate is the core's that fuses it."""
    from ship_ident.bagio.read import ExtractSettings

    d = tmp_path_factory.mktemp('bags_v')
    bag, _, _ = make_bag(
        'usv', 'zigzag', 15.0, None, 20.0, 6, str(d / 'zz20v'),
        sensor_overrides={'gps_velocity_sigma': 0.1},
    )
    vt = '/gps/fix_velocity'
    res = extract(bag, ExtractSettings(gps_velocity_topic=vt, startup_s=0.0), causal=True)
    plain = extract(bag, ExtractSettings(startup_s=0.0), causal=True)
    assert not np.allclose(res.traj.u, plain.traj.u, atol=1e-6)
    _, rec = _play(
        ros_executable,
        colcon_install,
        tmp_path,
        bag,
        len(res.traj),
        {
            'rate': 0.0,
            'causal': True,
            'republish_raw': True,
            'gps_velocity_topic': vt,
            'startup_s': 0.0,
        },
    )
    _check_equals_extract(rec, res)
    assert len(rec['fix']) == res.counts['gps']  # the raw topics (the velocity's too) replayed
