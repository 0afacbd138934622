"""
Untrusted files for the fault suite: damaged model directories and bags.

``bad_model_dirs(tmp)`` -> ``({name: (path, words, extra)}, marker)``: model directories derived
from a good RLS model (trained here by ``ship-ident train`` on a simulated CSV), each damaged in
one way; ``words`` are what the error line must name (each item: a word or a tuple of
alternatives); ``extra`` gives per-executable additions (``identifier``/``predictor``: parameters
``NAME:=VALUE``, ``evaluate``: CLI arguments; ``False`` = not applicable to that executable). The
pickles would create ``marker`` if anything unpickled them.

``bad_bags(tmp)`` -> ``{name: (path, words)}``: truncated, corrupt, empty and mistyped bags in
every storage the readers accept.
"""

import hashlib
import io
import json
import pickle
import shutil
import struct
import zipfile
from pathlib import Path

import numpy as np

from ros_testing import damage_bag


class _Marker:
    """Unpickling this calls ``open(path, 'w')``: the marker file appears."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, 'w'))


def marker_pickle(marker) -> bytes:
    return pickle.dumps(_Marker(marker), protocol=4)


def _sha(b):
    return hashlib.sha256(b).hexdigest()


def good_rls_model(tmp: Path):
    """(model dir, csv) of a small RLS model of the Mariner, dt 0.1 s, ship 'mariner'."""
    from ship_ident import cli

    csv = tmp / 'zigzag.csv'
    model = tmp / 'good_model'
    if not model.exists():
        assert (
            cli.main(['simulate', '--ship', 'mariner', '--duration', '120', '--out', str(csv)])
            == 0
        )
        assert (
            cli.main(
                [
                    'train',
                    '--data',
                    str(csv),
                    '--method',
                    'rls',
                    '--ship',
                    'mariner',
                    '--out',
                    str(model),
                    '--quiet',
                ]
            )
            == 0
        )
    return model, csv


def good_ensemble_model(tmp: Path, csv: Path):
    """Train and save a small mlp ensemble (2 block-resampled members, the center) of the data."""
    from ship_ident.data import read_csv, transitions
    from ship_ident.learning.uncertainty import Ensemble
    from ship_ident.model_io import save_model

    model = tmp / 'good_ensemble'
    if not model.exists():
        S, S_next = transitions([read_csv(str(csv))])
        e = Ensemble('mlp', k=2, seed=0, max_steps=30, width=8)
        e.fit(S, S_next)
        assert e.center is not None
        save_model(model, e, {'dt': 0.1, 'ship': 'mariner'})
    return model


def _variant(
    good: Path,
    dst: Path,
    edit_meta=None,
    weights: bytes = None,
    keep_sha=False,
    remove=(),
    add=None,
):
    shutil.copytree(good, dst)
    meta_p, w_p = dst / 'metadata.json', dst / 'weights.safetensors'
    meta = json.loads(meta_p.read_text())
    if weights is not None:
        w_p.write_bytes(weights)
        if not keep_sha:
            meta['weights_sha256'] = _sha(weights)
    if edit_meta:
        edit_meta(meta)
    meta_p.write_text(json.dumps(meta))
    for name in remove:
        (dst / name).unlink()
    for name, data in (add or {}).items():
        (dst / name).write_bytes(data)
    return dst


def _safetensors(arrays: dict) -> bytes:
    from safetensors.numpy import save

    return save({k: np.ascontiguousarray(v) for k, v in arrays.items()})


def bad_model_dirs(tmp: Path):
    tmp = Path(tmp)
    marker = tmp / 'MARKER_unpickled'
    good, csv = good_rls_model(tmp)
    pk = marker_pickle(marker)
    zbuf = io.BytesIO()
    with zipfile.ZipFile(zbuf, 'w') as z:  # the torch.save layout, with the payload as data.pkl
        z.writestr('archive/data.pkl', pk)
        z.writestr('archive/version', '3\n')
    w = (good / 'weights.safetensors').read_bytes()
    from safetensors.numpy import load

    tensors = load(w)
    wrong = {
        k: (np.zeros((v.shape[0] + 1,) + v.shape[1:], v.dtype) if v.ndim else v)
        for k, v in tensors.items()
    }
    wrong_bytes = _safetensors(wrong)

    def shapes(meta):
        meta['tensors'] = {
            k: {'shape': list(v.shape), 'dtype': str(v.dtype)} for k, v in wrong.items()
        }

    def huge_header():
        return struct.pack('<Q', 2**62) + b'{}'

    cases = {}
    d = tmp / 'cases'
    d.mkdir(exist_ok=True)

    def add(name, words, extra=None, **kw):
        cases[name] = (_variant(good, d / name, **kw), words, extra or {})

    add('pickle_weights', ['pickle'], weights=pk, keep_sha=True)
    add('pickle_weights_matching_sha', ['pickle'], weights=pk)
    add('torch_zip_weights', [('zip', 'torch', 'pickle')], weights=zbuf.getvalue())
    add(
        'pickle_instead_of_safetensors',
        [('missing', 'pickle')],
        remove=['weights.safetensors'],
        add={'weights.pkl': pk, 'model.pt': pk},
    )
    add('truncated_weights', ['truncated'], weights=w[: len(w) // 2])
    add('huge_header_weights', [('truncated', 'not a safetensors')], weights=huge_header())
    add('shape_mismatch_declared', [('shape', 'match')], weights=wrong_bytes, edit_meta=shapes)
    add('shape_mismatch_undeclared', [('shape', 'match', 'differ')], weights=wrong_bytes)
    add('garbage_json', ['json'])
    (d / 'garbage_json' / 'metadata.json').write_bytes(
        b'{"format": "ship_ident-model", garbage \x00\xff'
    )
    add('metadata_not_object', [('not a ship_ident model', 'format', 'object')])
    (d / 'metadata_not_object' / 'metadata.json').write_text('[1, 2, 3]')
    add(
        'other_package_version',
        ['version'],
        edit_meta=lambda m: m.update(package_version='99.0.0'),
    )
    add('other_format_version', ['version'], edit_meta=lambda m: m.update(format_version=99))
    add(
        'other_method',
        [('method', 'unknown')],
        edit_meta=lambda m: m.update(method='no-such-method'),
    )
    add(
        'other_dt',
        ['dt'],
        extra={'identifier': ['dt:=0.1'], 'predictor': ['dt:=0.1']},
        edit_meta=lambda m: m.update(dt=0.5),
    )
    add(
        'other_ship',
        ['ship'],
        extra={'identifier': False, 'predictor': False, 'evaluate': ['--ship', 'mariner']},
        edit_meta=lambda m: m.update(ship='usv'),
    )
    add(
        'bad_rollout_scale',
        [('rollout scale',)],
        edit_meta=lambda m: m['uncertainty']['calibration'].update(rollout_scale=[1.0, -2.0, 3.0]),
    )
    add(
        'bad_rollout_rho',
        [('rollout rho',)],
        edit_meta=lambda m: m['uncertainty']['calibration'].update(rollout_rho=[0.0, 0.5, 1.0]),
    )
    # the block-bootstrap parameter covariance (rls fitted offline) and its block lengths
    neg = dict(tensors, boot_cov=-np.abs(tensors['boot_cov']))
    add('negative_boot_cov', [('boot_cov', 'negative')], weights=_safetensors(neg))
    asym = dict(tensors, boot_cov=tensors['boot_cov'].copy())
    asym['boot_cov'][2, 0, 1] += 1.0 + abs(float(asym['boot_cov'][2, 0, 1]))
    add('asymmetric_boot_cov', [('boot_cov', 'symmetric')], weights=_safetensors(asym))
    add(
        'bad_boot_block_lengths',
        [('boot_block_lengths',)],
        edit_meta=lambda m: m['config'].update(boot_block_lengths=[0, 1, 'x']),
    )
    # an ensemble's center (the point prediction): its configuration, its tensors
    ens = good_ensemble_model(tmp, csv)
    cases['bad_ensemble_center'] = (
        _variant(
            ens,
            d / 'bad_ensemble_center',
            edit_meta=lambda m: m['config'].update(center=[1, 2]),
        ),
        [('center',)],
        {'identifier': False},
    )
    cases['ensemble_center_without_config'] = (
        _variant(
            ens,
            d / 'ensemble_center_without_config',
            edit_meta=lambda m: m['config'].pop('center'),
        ),
        [('unexpected', 'center')],
        {'identifier': False},
    )
    add(
        'config_garbage',
        [('rls', 'model', 'config')],
        edit_meta=lambda m: m.update(config={'hyperparameters': [1]}),
    )
    empty = d / 'empty_dir'
    empty.mkdir(exist_ok=True)
    cases['empty_dir'] = (empty, [('metadata', 'not a model', 'no model')], {'identifier': False})
    cases['missing_dir'] = (
        d / 'no_such_dir',
        [('no such', 'missing', 'not found')],
        {'identifier': False},
    )
    return cases, marker, csv


def snapshot(path: Path):
    """
    Return {relative path: sha256} of a directory (None if it does not exist).

    It proves that nothing changed.
    """
    path = Path(path)
    if not path.exists():
        return None
    out = {}
    for p in sorted(path.rglob('*')):
        if p.is_file():
            out[str(p.relative_to(path))] = _sha(p.read_bytes())
    return out


# =============================================================================================
# bags
# =============================================================================================
def usv_messages(duration_s=30.0, seed=3):
    from ship_ident.bagio.sensors import SensorConfig, simulate_sensors
    from ship_ident.bagio.write import sensor_messages
    from ship_ident.maneuvers import simulate

    return sensor_messages(
        simulate_sensors(
            simulate('usv', 'zigzag', 15.0, rate_hz=50.0, duration_s=duration_s),
            SensorConfig(),
            seed=seed,
        )
    )


def bad_bags(tmp: Path):
    from ship_ident.bagio.write import Outgoing, write_messages

    tmp = Path(tmp)
    msgs = usv_messages(20.0)
    cases = {}
    rng = np.random.default_rng(11)
    for storage, name in (
        ('mcap', 'b_mcap'),
        ('sqlite3', 'b_sqlite'),
        ('ros1', 'b.bag'),
        ('mcap-file', 'b.mcap'),
    ):
        for damage in (
            'truncate_half',
            'truncate_tail',
            'garbage_middle',
            'zero_length',
            'random_bytes',
        ):
            bag = write_messages(tmp / f'{damage}_{name}', msgs, storage=storage)
            damage_bag(bag, damage, rng)
            cases[f'{storage}:{damage}'] = (Path(bag), [str(bag)])
    # rosbag2 directory with a broken metadata.yaml
    bag = write_messages(tmp / 'bad_yaml', msgs, storage='mcap')
    (Path(bag) / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed\n\t: :')
    cases['mcap:garbage_metadata_yaml'] = (Path(bag), [str(bag)])
    # a topic missing, a topic of another type
    bag = write_messages(tmp / 'no_rudder', [m for m in msgs if m.topic != '/rudder'])
    cases['missing_rudder_topic'] = (Path(bag), [str(bag), '/rudder'])
    other = [
        Outgoing(m.topic, m.msgtype, m.log_ns, dict(m.values))
        for m in msgs
        if m.topic != '/rudder'
    ]
    other += [
        Outgoing('/rudder', 'sensor_msgs/msg/Imu', m.log_ns + 1, m.values)
        for m in msgs[:200]
        if m.topic == '/imu/data'
    ]
    other.sort(key=lambda m: m.log_ns)
    bag = write_messages(tmp / 'imu_on_rudder', other)
    cases['wrong_type_on_rudder'] = (Path(bag), [str(bag), '/rudder'])
    junk = tmp / 'junk.mcap'
    junk.write_bytes(b'not an mcap file at all' * 10)
    cases['not_a_bag_file'] = (junk, [str(junk)])
    empty = tmp / 'empty_dir'
    empty.mkdir(exist_ok=True)
    cases['empty_dir'] = (empty, [str(empty)])
    cases['missing'] = (tmp / 'no_such_bag', [str(tmp / 'no_such_bag')])
    return cases
