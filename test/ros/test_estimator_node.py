"""
The installed ``estimator`` executable fed a bag's messages by another process.

What ``ros2 bag play`` + estimator publishes must be what ``player causal:=true`` publishes: the
live estimate of the core (:func:`ship_ident.bagio.estimate.estimate` with ``causal=True``, which
the player replays), here computed in the test process from the same bag, to 1e-9.
"""

import math

import numpy as np
import pytest

from ros_testing import feed_estimator as feed
from ship_ident.bagio.estimate import NS, estimate
from ship_ident.bagio.read import ExtractSettings, read_sensors
from ship_ident.commands.make_bag import make_bag


def _ns(sec, nsec):
    return int(sec) * NS + int(nsec)


@pytest.fixture(scope='module')
def bag_js(tmp_path_factory):
    d = tmp_path_factory.mktemp('bags')
    path, truth, _ = make_bag(
        'usv', 'zigzag', 15.0, None, 50.0, 7, str(d / 'zz50js'), rudder_type='jointstate'
    )
    return path


def test_estimator_fed_a_bag_equals_the_players_causal_estimate(
    ros_executable, colcon_install, tmp_path, bag_js
):
    settings = ExtractSettings(max_stamp_skew_s=1e9)
    res = estimate(read_sensors(bag_js, settings), causal=True)
    log, rec = feed(
        ros_executable,
        colcon_install,
        tmp_path,
        bag_js,
        {'max_stamp_skew_s': '1000000000.0', 'rudder_type': 'jointstate'},
    )
    tr = res.traj
    st, od = rec['state'], rec['odom']
    assert len(tr) > 150
    assert len(st) == len(tr) == len(od) == len(rec['rudder']), (len(st), len(tr))
    assert [_ns(m[0], m[1]) for m in st] == [int(g) for g in res.grid_ns]
    assert {m[2] for m in st} == {'base_link'}
    assert np.allclose([m[3] for m in st], tr.u, rtol=0, atol=1e-9)
    assert np.allclose([m[4] for m in st], -tr.v, rtol=0, atol=1e-9)
    assert np.allclose([m[5] for m in st], -tr.r, rtol=0, atol=1e-9)
    assert np.allclose(rec['rudder'], tr.delta, rtol=0, atol=1e-9)
    assert {(m[2], m[3]) for m in od} == {('odom', 'base_link')}
    assert np.allclose([m[4] for m in od], tr.y, atol=1e-9)  # x East
    assert np.allclose([m[5] for m in od], tr.x, atol=1e-9)  # y North
    yaw = np.array([2 * math.atan2(m[6], m[7]) for m in od])
    d = yaw - (math.pi / 2 - tr.psi)
    assert np.allclose(np.arctan2(np.sin(d), np.cos(d)), 0.0, atol=1e-9)
    cov = np.array([m[11] for m in od])
    assert np.all(cov[:, 0] > 0) and np.all(cov[:, 7] > 0)  # the filter's variances of u, v
    diag = rec['diag']['values']
    assert int(diag['published']) == len(tr)
    assert int(diag['rejected']) == 0
    # the default start-up: the first 30 s after the first fix are not published, counted
    assert int(diag['dropped: start-up: the first 30 s of the filter']) == res.dropped[
        'start-up: the first 30 s of the filter'
    ] >= 299
    assert float(diag['innovation_nis_mean']) < 6.0  # consistent fixes: about 2


@pytest.mark.parametrize('executor', ['events', 'single'])
def test_auto_rudder_type(ros_executable, colcon_install, tmp_path, tmp_path_factory, executor):
    """
    Check that rudder_type auto (the default) subscribes with the rudder publisher's type.

    With either executor (the EventsExecutor by default, the SingleThreadedExecutor on request)
    the states are the same.
    """
    d = tmp_path_factory.mktemp('bags_f')
    bag, _, _ = make_bag(
        'usv', 'zigzag', 15.0, None, 20.0, 8, str(d / 'zz20js'), rudder_type='jointstate'
    )
    log, rec = feed(
        ros_executable,
        colcon_install,
        tmp_path,
        bag,
        {'max_stamp_skew_s': '1000000000.0', 'executor': executor, 'startup_s': '0.0'},
    )
    res = estimate(
        read_sensors(bag, ExtractSettings(max_stamp_skew_s=1e9, startup_s=0.0)), causal=True
    )
    assert 'subscribed as sensor_msgs/msg/JointState' in log
    assert len(rec['state']) == len(res.traj)
    assert np.allclose([m[3] for m in rec['state']], res.traj.u, atol=1e-9)


def test_estimator_with_gps_velocity_equals_the_players_causal_estimate(
    ros_executable, colcon_install, tmp_path, tmp_path_factory
):
    """With gps_velocity_topic set, the node subscribes it (auto type) and equals the core."""
    d = tmp_path_factory.mktemp('bags_v')
    bag, _, _ = make_bag(
        'usv',
        'zigzag',
        15.0,
        None,
        20.0,
        9,
        str(d / 'zz20v'),
        rudder_type='jointstate',  # stamped (a Float64 takes the node's clock at reception)
        sensor_overrides={'gps_velocity_sigma': 0.1},
    )
    settings = ExtractSettings(
        max_stamp_skew_s=1e9, gps_velocity_topic='/gps/fix_velocity', startup_s=0.0
    )
    res = estimate(read_sensors(bag, settings), causal=True)
    plain = estimate(
        read_sensors(bag, ExtractSettings(max_stamp_skew_s=1e9, startup_s=0.0)), causal=True
    )
    assert not np.allclose(res.traj.u, plain.traj.u, atol=1e-6)  # the velocity is used
    log, rec = feed(
        ros_executable,
        colcon_install,
        tmp_path,
        bag,
        {
            'max_stamp_skew_s': '1000000000.0',
            'gps_velocity_topic': '/gps/fix_velocity',
            'startup_s': '0.0',
        },
    )
    assert 'subscribed as geometry_msgs/msg/TwistWithCovarianceStamped' in log
    st = rec['state']
    assert len(st) == len(res.traj)
    assert [_ns(m[0], m[1]) for m in st] == [int(g) for g in res.grid_ns]
    assert np.allclose([m[3] for m in st], res.traj.u, rtol=0, atol=1e-9)
    assert np.allclose([m[4] for m in st], -res.traj.v, rtol=0, atol=1e-9)
    diag = rec['diag']['values']
    assert int(diag['gps_velocity_fused']) > 80  # 5 Hz over ~20 s
    assert float(diag['gps_velocity_rate_hz']) > 0
