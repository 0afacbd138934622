"""Shared test set-up.

Every process that starts DDS keeps it on loopback: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
and a ``ROS_DOMAIN_ID`` private to this test session are set here, before anything imports rclpy,
and passed on to every child process through :func:`ros_env`.
"""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('SHIP_IDENT_TEST_DOMAIN', str(20 + os.getpid() % 80))
os.environ['ROS_DOMAIN_ID'] = os.environ['SHIP_IDENT_TEST_DOMAIN']
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


def ros_env(**extra) -> dict:
    """Environment for a child process that may start DDS: loopback only, this session's domain."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = os.environ['ROS_DOMAIN_ID']
    env['PATH'] = f'{VENV_BIN}{os.pathsep}{env.get("PATH", "")}'
    env['PYTHONUNBUFFERED'] = '1'
    env.update({k: str(v) for k, v in extra.items()})
    return env


@pytest.fixture(scope='session')
def colcon_install(tmp_path_factory):
    """A real ``colcon build`` of this package into a temporary workspace; returns its install/ dir.

    Executables are then resolved as ``ros2 run`` does: the package's ament index prefix +
    ``lib/ship_ident/<name>``.
    """
    colcon = shutil.which('colcon', path=str(VENV_BIN)) or shutil.which('colcon')
    if colcon is None:
        pytest.fail('colcon is not installed (pip install colcon-common-extensions)')
    ws = tmp_path_factory.mktemp('colcon_ws')
    src = ws / 'src' / 'ship_ident'
    src.parent.mkdir(parents=True)
    ignore = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', '__pycache__',
                                    '*.egg-info', '.pytest_cache', '.hypothesis', 'results')
    shutil.copytree(REPO, src, ignore=ignore)
    proc = subprocess.run([colcon, 'build', '--base-paths', 'src', '--event-handlers', 'console_cohesion+'],
                          cwd=ws, env=ros_env(), capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        pytest.fail(f'colcon build failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}')
    return ws / 'install'


def resolve_executable(install_dir: Path, name: str) -> Path:
    """Find ``name`` the way ``ros2 run ship_ident <name>`` does, via the ament index."""
    from ament_index_python.packages import get_package_prefix
    old = os.environ.get('AMENT_PREFIX_PATH')
    os.environ['AMENT_PREFIX_PATH'] = str(install_dir / 'ship_ident')
    try:
        prefix = Path(get_package_prefix('ship_ident'))
    finally:
        if old is None:
            del os.environ['AMENT_PREFIX_PATH']
        else:
            os.environ['AMENT_PREFIX_PATH'] = old
    exe = prefix / 'lib' / 'ship_ident' / name
    if not exe.is_file() or not os.access(exe, os.X_OK):
        raise FileNotFoundError(f'{exe} is not an executable')
    return exe


def installed_env(install_dir: Path, **extra) -> dict:
    """:func:`ros_env` plus what ``source install/setup.bash`` would set for this package."""
    env = ros_env(**extra)
    prefix = Path(install_dir) / 'ship_ident'
    site = sorted(prefix.glob('lib/python3*/site-packages'))
    if site:
        env['PYTHONPATH'] = os.pathsep.join([str(site[0])] + [p for p in [env.get('PYTHONPATH')] if p])
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(prefix)] + [p for p in [env.get('AMENT_PREFIX_PATH')] if p])
    return env


@pytest.fixture(scope='session')
def ros_executable(colcon_install):
    """``ros_executable('simulator')`` -> path of the colcon-installed executable."""
    def _get(name: str) -> Path:
        return resolve_executable(colcon_install, name)
    return _get
