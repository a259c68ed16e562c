"""Bags from other tools and bad bags through ``analyze``, ``replay`` and ``bag recover``
(issue 19, items 5, 6 and 8).

Accepted: an MCAP without a Statistics record (or without any summary), lz4 and zstd chunks
(the mcap library's writer), and rosbag2 bags with ``compression_mode`` file and message
(rosbags' writer): analysis gives the summary of the original, replay publishes it, and
recover writes a bag that reads back. Refused, by a child process measured here (exit
status 2, one line on stderr, no traceback, within 20 s and 400 MB of peak RSS): corrupt lz4
and zstd chunks, a zstd bomb (one 1 GiB message in a 33 KB file) and a chunk that lies about
its size, a bad record length, a bad CRC, a JSON or schemaless channel on a suite topic, and
``replay --start nan`` and its kin. Recover skips what is damaged, goes on after it and says
so; it keeps every message that checks out and nothing that does not.
"""

import json
import shutil
import struct
import subprocess
import sys

from mcap.writer import CompressionType
import pytest

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.reader import BagReader
from pbc_formation.bag.recover import scan_mcap
from pbc_formation.cli import main

from bad_input_cases import run_measured
import bag_fixtures as bf

MAX_SECONDS = 20.0
MAX_RSS_MB = 400.0


def run_child(*args, timeout=60.0):
    """``python -m pbc_formation.cli ARGS`` in a child: (status, stdout, stderr, wall time
    [s], peak RSS [MB]) of that child alone; killed after ``timeout`` s."""
    m = run_measured([sys.executable, '-m', 'pbc_formation.cli', *map(str, args)],
                     timeout=timeout, stdin=subprocess.DEVNULL)
    return m.returncode, m.stdout, m.stderr, m.wall_s, m.peak_rss_mb


def refused(*args, match):
    """Assert the child refuses: exit 2, one line naming ``match``, bounded; the line."""
    status, _, err, seconds, rss = run_child(*args)
    lines = err.strip().splitlines()
    assert status == 2, (status, err)
    assert len(lines) == 1 and 'Traceback' not in err, err
    assert ': error: ' in lines[0] and match in lines[0], lines[0]
    assert seconds < MAX_SECONDS and rss < MAX_RSS_MB, (seconds, rss, args)
    return lines[0]


@pytest.fixture(scope='module')
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp('corpus')
    # chunks of 32 KB, whatever the machine's speed (no flush by the wall clock)
    src, _ = bf.synthetic_bag(root / 'src', seconds=4.0, rate_hz=60.0, chunk_size=32 * 1024,
                              flush_period=1e9)
    bags = {'src': src}
    bags['nostats'] = bf.mcap_copy(src, root / 'nostats', use_statistics=False).parent
    bags['nosummary'] = bf.mcap_copy(src, root / 'nosummary', use_statistics=False,
                                     use_summary_offsets=False).parent
    bags['lz4'] = bf.mcap_copy(src, root / 'lz4', compression=CompressionType.LZ4).parent
    bags['zstd'] = bf.mcap_copy(src, root / 'zstd', compression=CompressionType.ZSTD).parent
    bags['file'] = bf.rosbags_copy(src, root / 'file', 'file')
    bags['message'] = bf.rosbags_copy(src, root / 'message', 'message')
    return root, bags


def _summary(capsys, *args):
    capsys.readouterr()
    assert main(['analyze', *map(str, args), '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    out.pop('bag')
    return out


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize('name', ['nostats', 'nosummary', 'lz4', 'zstd', 'file', 'message'])
def test_bags_from_other_tools_read_analyze_replay_recover(corpus, name, tmp_path, capsys):
    root, bags = corpus
    bag = bags[name]
    want = _summary(capsys, bags['src'])
    assert _summary(capsys, bag) == want
    with BagReader(bags['src']) as a, BagReader(bag) as b:
        assert {t.name: t.count for t in b.topics.values()} == \
            {t.name: t.count for t in a.topics.values()}
        span = (a.start_ns, a.end_ns, a.message_count)
        assert (b.start_ns, b.end_ns, b.message_count) == span
        assert [m[:4] + (m.data,) for m in b.messages()] == \
            [m[:4] + (m.data,) for m in a.messages()]
        b.validate()
    assert main(['replay', str(bag), '--rate', '1000']) == 0
    err = capsys.readouterr().err.strip().splitlines()
    # (at 1000 x publishing lags the schedule: replay may say so, issue 14)
    err = [ln for ln in err if not ln.startswith('replay: warning: ') or 'ms behind' not in ln]
    assert len(err) == 1 and err[0].startswith('replayed 3155 messages of 15 topics'), err
    out = tmp_path / 'recovered'
    assert main(['bag', 'recover', str(bag), '-o', str(out), '--json']) == 0
    report = json.loads(capsys.readouterr().out)
    assert report['messages'] == 5083 and report['damage'] == []
    assert _summary(capsys, out) == want
    meta = (out / 'metadata.yaml').read_text()
    assert "compression_mode: ''" in meta
    if name == 'message':            # recover in place: the new bag reads back too
        inplace = _copy(bag, tmp_path / 'inplace')
        assert main(['bag', 'recover', str(inplace)]) == 0
        assert _summary(capsys, inplace) == want


def _damaged(corpus, tmp_path, name, index, how):
    """A copy of corpus bag ``name`` with its chunk ``index`` damaged by ``how``(path,
    offset, length); (bag dir, messages in the bag, messages in that chunk)."""
    root, bags = corpus
    bag = _copy(bags[name], tmp_path / f'{name}_bad')
    mcap = next(bag.glob('*.mcap'))
    offset, length, n = bf.chunks(mcap.read_bytes())[index]
    how(mcap, offset, length)
    return bag, bf.message_count(next(bags[name].glob('*.mcap'))), n


def chunk_offset(corpus, name, index):
    return bf.chunks(next(corpus[1][name].glob('*.mcap')).read_bytes())[index][0]


def _corrupt_data(mcap, offset, length):
    bf.flip(mcap, offset + length // 2, 16)


def _bad_length(mcap, offset, length):
    data = bytearray(mcap.read_bytes())
    struct.pack_into('<Q', data, offset + 1, length + 10**6)
    mcap.write_bytes(bytes(data))


def _recover(bag, out, capsys):
    capsys.readouterr()
    assert main(['bag', 'recover', str(bag), '-o', str(out), '--json']) == 0
    return json.loads(capsys.readouterr().out)


def _kept_is_original(recovered, original):
    """Every recovered message is one of the original's (no garbage)."""
    with BagReader(original) as a, BagReader(recovered) as b:
        orig = {(m.topic, m.log_time, m.data) for m in a.messages()}
        got = [(m.topic, m.log_time, m.data) for m in b.messages()]
    assert set(got) <= orig
    return len(got)


@pytest.mark.parametrize('name', ['lz4', 'zstd'])
def test_corrupt_compressed_chunk(corpus, tmp_path, capsys, name):
    bag, total, lost = _damaged(corpus, tmp_path, name, 3, _corrupt_data)
    line = refused('analyze', bag, match='damaged MCAP (offset ')
    # zstd without a frame checksum may decompress the flipped bytes: the chunk CRC sees it
    assert f'corrupt {name} data' in line or 'chunk CRC mismatch' in line
    assert 'bag recover' in line
    refused('replay', bag, match='damaged MCAP')
    report = _recover(bag, tmp_path / 'rec', capsys)
    assert report['messages'] == total - lost and report['messages_in_summary'] == total
    assert len(report['damage']) == 1 and report['damage'][0]['offset'] == chunk_offset(
        corpus, name, 3)
    assert _kept_is_original(tmp_path / 'rec', corpus[1][name]) == total - lost
    _summary(capsys, tmp_path / 'rec')        # analysable


def test_bad_crc_in_an_uncompressed_chunk(corpus, tmp_path, capsys):
    bag, total, lost = _damaged(corpus, tmp_path, 'src', 5,
                                lambda p, o, n: bf.flip(p, o + n - 40))   # message data
    refused('analyze', bag, match='chunk CRC mismatch')
    with pytest.raises(BagError, match='chunk CRC mismatch'):
        BagReader(bag).validate()
    refused('replay', bag, match='chunk CRC mismatch')
    report = _recover(bag, tmp_path / 'rec', capsys)
    assert report['messages'] == total - lost and 0 < lost < total
    assert _kept_is_original(tmp_path / 'rec', corpus[1]['src']) == total - lost


def test_bad_record_length_in_the_middle(corpus, tmp_path, capsys):
    # an uncompressed chunk: recover resynchronises on the chunk's own records, all kept
    bag, total, lost = _damaged(corpus, tmp_path, 'src', 5, _bad_length)
    refused('analyze', bag, match='damaged MCAP (offset ')
    refused('replay', bag, match='damaged MCAP')
    report = _recover(bag, tmp_path / 'rec', capsys)
    assert report['messages'] == total == 5083
    assert _kept_is_original(tmp_path / 'rec', corpus[1]['src']) == total
    # a zstd chunk cannot be read without its length: that chunk only is lost
    bag, total, lost = _damaged(corpus, tmp_path / 'z', 'zstd', 1, _bad_length)
    report = _recover(bag, tmp_path / 'recz', capsys)
    assert report['messages'] == total - lost and 0 < lost < total / 3
    assert len(report['damage']) == 1
    assert report['damage'][0]['offset'] == chunk_offset(corpus, 'zstd', 1)
    # the CLI's line says how many of how many, and where
    bag2 = _copy(bag, tmp_path / 'again')
    capsys.readouterr()
    assert main(['bag', 'recover', str(bag2)]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith(f'recovered {total - lost} of {total} messages') and \
        'skipped 1 damaged region(s)' in line and 'runs past the next valid record' in line


def test_zstd_bomb_refused_in_bounded_memory(tmp_path):
    bomb = bf.bomb(tmp_path / 'bomb').parent              # one 1 GiB message, 33 KB file
    assert bomb.stat().st_size < 10**6
    for command in (['analyze'], ['replay'], ['bag', 'recover']):
        line = refused(*command, bomb, match='over the decompression limit of 256 MiB')
        assert '--max-decompressed' in line
    refused('analyze', bomb, '--max-decompressed', '64', match='limit of 64 MiB')
    refused('analyze', bomb, '--max-decompressed', '0', match='--max-decompressed')


def test_chunk_that_lies_about_its_size(tmp_path, capsys):
    liar = bf.bomb(tmp_path / 'liar', declared=1000).parent   # decompresses to 1 GiB
    refused('analyze', liar, match='decompresses to more than 1001 bytes')
    refused('replay', liar, match='damaged MCAP')
    status, out, err, seconds, rss = run_child('bag', 'recover', liar, '-o', tmp_path / 'r')
    assert status == 0 and seconds < MAX_SECONDS and rss < MAX_RSS_MB, (err, rss)
    assert 'recovered 0 messages' in out and 'skipped 1 damaged region(s)' in out


@pytest.mark.parametrize('encoding, schema', [('json', 'jsonschema'), ('cdr', None),
                                              ('json', None)])
def test_foreign_channel_on_a_suite_topic_is_not_replayed(tmp_path, encoding, schema):
    bag = bf.foreign_encoding_bag(tmp_path / 'b', '/mocap/poses', encoding, schema).parent
    line = refused('replay', bag, match='topic /mocap/poses has message encoding')
    assert 'not ROS 2 CDR' in line
    if encoding == 'json':
        refused('analyze', bag, match='not ROS 2 CDR')


@pytest.mark.parametrize('flags', [['--start', 'nan'], ['--start', 'inf'], ['--start', '-1'],
                                   ['--duration', 'nan'], ['--duration', '0'],
                                   ['--rate', 'inf'], ['--max-decompressed', 'x']])
def test_replay_flags_refused_in_argparse(corpus, flags, capsys):
    with pytest.raises(SystemExit) as info:
        main(['replay', str(corpus[1]['src']), *flags])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f'pbc-formation replay: error: argument '
                                               f'{flags[0]}: '), err


def test_replay_start_nan_in_a_child(corpus):
    refused('replay', corpus[1]['src'], '--start', 'nan', match='argument --start')


def test_replay_refuses_damage_before_publishing(corpus, tmp_path, ctx):
    from pbc_formation.nodes.replay import Replayer
    bag, _, _ = _damaged(corpus, tmp_path, 'src', 2, lambda p, o, n: bf.flip(p, o + n - 40))
    with pytest.raises(BagError, match='chunk CRC mismatch'):
        Replayer(bag, context=ctx)


def test_recover_writes_nothing_that_does_not_read_back(corpus, tmp_path, monkeypatch):
    from pbc_formation.bag import recover
    write = recover._write

    def damaging_write(scan, target, src_dir):          # a writer that damages its output
        out = write(scan, target, src_dir)
        offset, length, _ = bf.chunks(target.read_bytes())[1]
        bf.flip(target, offset + length - 40)
        return out
    monkeypatch.setattr(recover, '_write', damaging_write)
    bag = _copy(corpus[1]['src'], tmp_path / 'bag')
    before = sorted((p.name, p.read_bytes()) for p in bag.iterdir())
    with pytest.raises(BagError, match='the recovered bag does not read back .*CRC'):
        recover.recover_bag(bag)
    assert sorted((p.name, p.read_bytes()) for p in bag.iterdir()) == before
    with pytest.raises(BagError, match='does not read back'):
        recover.recover_bag(bag, tmp_path / 'out')
    assert list((tmp_path / 'out').iterdir()) == []


@pytest.mark.parametrize('compression, chunk_size', [(CompressionType.ZSTD, 16 * 1024),
                                                     (CompressionType.LZ4, 4 * 1024)])
@pytest.mark.parametrize('closer', [0x02, 0x0F])     # footer, Data End
def test_bad_chunk_length_resyncs_on_the_next_valid_record(corpus, tmp_path, compression,
                                                           chunk_size, closer):
    # a compressed chunk whose length is bad is lost; the walk goes on with the message
    # index after it, whatever the chunk's last byte: one that reads as a footer or Data End
    # opcode (its length taken from the message index's head) closes nothing
    mcap = bf.mcap_copy(corpus[1]['src'], tmp_path / 'copy', compression=compression,
                        chunk_size=chunk_size)
    data = mcap.read_bytes()
    total = bf.message_count(mcap)
    layout = bf.chunks(data)
    assert len(layout) > 10
    with BagReader(corpus[1]['src']) as reader:
        orig = {(m.topic, m.log_time, m.data) for m in reader.messages()}
    for index in (1, len(layout) // 2, len(layout) - 1):
        offset, length, lost = layout[index]
        bad = bytearray(data)
        struct.pack_into('<Q', bad, offset + 1, length + 10**6)
        bad[offset + 9 + length - 1] = closer
        mcap.write_bytes(bytes(bad))
        scan = scan_mcap(mcap)
        assert len(scan.messages) == total - lost and 0 < lost < total / 10, index
        assert [(d.offset, d.skipped) for d in scan.damage] == [(offset, 9 + length)]
        assert scan.complete
        assert {(scan.channels[m.channel_id].topic, m.log_time, m.data)
                for m in scan.messages} <= orig and len(orig) == total


def test_corpus_bytes_do_not_depend_on_the_build(tmp_path):
    # the damage tests aim at one known layout: the synthetic bag is chunked by size only
    # (no flush by the wall clock) and its CDR has no uninitialised padding bytes
    runs = []
    for k in range(2):
        bag, _ = bf.synthetic_bag(tmp_path / f'b{k}', seconds=0.5, chunk_size=8 * 1024,
                                  flush_period=1e9)
        mcap = next(bag.glob('*.mcap'))
        with BagReader(bag) as reader:
            runs.append(([(m.topic, m.log_time, m.data) for m in reader.messages()],
                         [(o, n, c) for o, n, c in bf.chunks(mcap.read_bytes())]))
    assert runs[0] == runs[1] and len(runs[0][1]) > 3
