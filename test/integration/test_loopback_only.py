"""No DDS traffic leaves the loopback (ENVIRONMENT.md: "DDS on these machines: keep it on
loopback").

A raw AF_PACKET socket is bound to every non-loopback interface of /sys/class/net (and one
to lo, as a positive control) before any DDS participant of the test exists. Then a real
exchange between two processes runs: the installed `driver` (sim x20, /clock) publishes
str/state and a node created in this process receives it. Every captured frame is parsed
(Ethernet [VLAN] / IPv4 or IPv6 / UDP); the test fails on any UDP datagram on a non-loopback
interface that carries an RTPS payload (b'RTPS'), uses a DDS well-known port (7400 + 250 *
domain + 0..249, for this session's domain and domain 0; peer port >= 1024, see is_dds) or
goes to a Fast DDS discovery multicast group (239.255.0.1, ff1e::ffff:efff:1).

Why the test can fail (it is not vacuous):
  - messages must really arrive (all 240 samples), so DDS was in use while capturing;
  - positive control: the very same capture and parser code, bound to lo, must see RTPS
    datagrams of this exchange (Fast DDS discovery runs over UDP even when the data uses
    shared memory);
  - self-check datagram: one UDP datagram whose payload starts with b'RTPS' is sent to the
    machine's OWN address of each non-loopback interface (never to another host, never a
    broadcast). Linux delivers traffic to a local address through lo, not through the
    interface that owns the address, so it is expected on the lo capture with that
    interface's address as destination, and the classifier must flag it. It is excluded from
    the verdict by its random token. No frame is ever put on a real interface by this test,
    so a capture of an idle interface cannot be shown to receive something; instead the
    binding of each socket (getsockname) and its kernel statistics (PACKET_STATISTICS: no
    drops) are checked.
Also checked: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST in the environment of the spawned
process (/proc/<pid>/environ) and of this process.

Needs root (raw sockets): skipped with the reason otherwise, or when there is no
non-loopback interface.
"""

from __future__ import annotations

import errno
import pathlib
import fcntl
import os
import select
import socket
import struct
import subprocess
import threading
import time

import pytest

from conftest import executable, Proc

pytestmark = pytest.mark.integration

ETH_P_ALL = 0x0003
SOL_PACKET = 263
PACKET_STATISTICS = 6
SO_RCVBUFFORCE = 33
SIOCGIFADDR = 0x8915
PACKET_OUTGOING = 4
SAMPLES = 240
DDS_MULTICAST = {'239.255.0.1', 'ff1e::ffff:efff:1'}   # Fast DDS default discovery groups


def _interfaces() -> list[str]:
    out = []
    for name in sorted(os.listdir('/sys/class/net')):
        try:
            hwtype = int(open(f'/sys/class/net/{name}/type').read())
        except OSError:
            continue
        if name != 'lo' and hwtype != 772:              # 772 = ARPHRD_LOOPBACK
            out.append(name)
    return out


def _ipv4_of(name: str) -> str | None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        res = fcntl.ioctl(s.fileno(), SIOCGIFADDR, struct.pack('256s', name[:15].encode()))
        return socket.inet_ntoa(res[20:24])
    except OSError:
        return None
    finally:
        s.close()


def _dds_ports(domain: int) -> set[int]:
    ports = set()
    for d in {domain, 0}:
        base = 7400 + 250 * d
        ports.update(range(base, base + 250))
    return ports


def parse_udp(frame: bytes):
    """(src, dst, sport, dport, payload) of an Ethernet/IP/UDP frame, else None.

    A non-first IPv4 fragment of a UDP datagram gives sport = dport = -1 (no UDP header).
    """
    if len(frame) < 14:
        return None
    etype, off = struct.unpack_from('!H', frame, 12)[0], 14
    while etype in (0x8100, 0x88A8) and len(frame) >= off + 4:     # VLAN tags
        etype, off = struct.unpack_from('!H', frame, off + 2)[0], off + 4
    if etype == 0x0800 and len(frame) >= off + 20:
        ihl = (frame[off] & 0x0F) * 4
        if frame[off + 9] != 17:
            return None
        src = socket.inet_ntop(socket.AF_INET, frame[off + 12:off + 16])
        dst = socket.inet_ntop(socket.AF_INET, frame[off + 16:off + 20])
        if struct.unpack_from('!H', frame, off + 6)[0] & 0x1FFF:    # fragment offset
            return src, dst, -1, -1, b''
        udp = off + ihl
    elif etype == 0x86DD and len(frame) >= off + 40:
        if frame[off + 6] != 17:                                    # no extension headers
            return None
        src = socket.inet_ntop(socket.AF_INET6, frame[off + 8:off + 24])
        dst = socket.inet_ntop(socket.AF_INET6, frame[off + 24:off + 40])
        udp = off + 40
    else:
        return None
    if len(frame) < udp + 8:
        return None
    sport, dport = struct.unpack_from('!HH', frame, udp)
    return src, dst, sport, dport, frame[udp + 8:]


def is_dds(pkt, ports: set[int]) -> bool:
    """RTPS payload, a DDS discovery group, or a DDS port with an unprivileged peer port.

    Every RTPS message starts with b'RTPS' (also with DDS Security), so that test alone
    catches DDS. The port test is a second net; it ignores datagrams whose other port is
    < 1024 (DNS, NTP, QUIC replies to an ephemeral port that happens to lie in a DDS range:
    for domains above ~100 the ranges overlap Linux's ephemeral ports 32768-60999).
    """
    src, dst, sport, dport, payload = pkt
    by_port = (sport in ports and dport >= 1024) or (dport in ports and sport >= 1024)
    return payload.startswith(b'RTPS') or dst in DDS_MULTICAST or by_port


class Capture(threading.Thread):
    """Raw capture on a set of interfaces, one AF_PACKET socket each, until stop()."""

    def __init__(self, names):
        super().__init__(daemon=True)
        self.socks = {}
        for name in names:
            s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(ETH_P_ALL))
            s.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 16 << 20)
            s.bind((name, 0))
            s.setblocking(False)
            self.socks[s] = name
        self.frames = {n: 0 for n in names}
        self.udp = {n: [] for n in names}       # (pkttype, parsed)
        self.down: set[str] = set()
        self._halt = threading.Event()
        self.error = None

    def run(self):
        try:
            while not self._halt.is_set():
                live = [s for s, n in self.socks.items() if n not in self.down]
                ready, _, _ = select.select(live, [], [], 0.05)
                for s in ready:
                    self._drain(s)
            for s, n in self.socks.items():     # what is still queued
                if n not in self.down:
                    self._drain(s)
        except Exception as exc:                # reported by the test, not lost in a thread
            self.error = exc

    def _drain(self, s):
        name = self.socks[s]
        while True:
            try:
                frame, addr = s.recvfrom(65535)
            except BlockingIOError:
                return
            except OSError as exc:
                if exc.errno != errno.ENETDOWN:
                    raise
                # an interface that is down carries nothing; the socket keeps reporting it
                self.down.add(name)
                return
            self.frames[name] += 1
            pkt = parse_udp(frame)
            if pkt is not None:
                # keep headers and the first bytes of the payload only
                self.udp[name].append((addr[2], pkt[:4] + (pkt[4][:64],)))

    def stop(self):
        self._halt.set()
        self.join(5)
        stats = {}
        for s, name in self.socks.items():
            packets, drops = struct.unpack('II', s.getsockopt(SOL_PACKET, PACKET_STATISTICS, 8))
            stats[name] = (packets, drops, s.getsockname()[0])
            s.close()
        return stats


def _environ(pid: int) -> dict[str, str]:
    with open(f'/proc/{pid}/environ', 'rb') as f:
        items = f.read().split(b'\0')
    return dict(i.decode(errors='replace').split('=', 1) for i in items if b'=' in i)


def test_dds_stays_on_loopback(tmp_path):
    if os.geteuid() != 0:
        pytest.skip('needs root: raw AF_PACKET capture sockets')
    ifaces = _interfaces()
    if not ifaces:
        pytest.skip('no non-loopback interface in /sys/class/net: nothing could leak')
    domain = int(os.environ['ROS_DOMAIN_ID'])
    ports = _dds_ports(domain)
    assert os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') == 'LOCALHOST'

    cap = Capture(ifaces + ['lo'])
    cap.start()
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from str_driver.rosutil import QOS_STREAM
    from str_msgs.msg import TrunkState

    # the in-test participant is created only now, so its discovery is captured too
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f'test_loopback_{os.getpid()}', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    steps = []
    node.create_subscription(TrunkState, 'str/state', lambda m: steps.append(m.step),
                             QOS_STREAM)
    drv = Proc([executable('str_driver', 'driver'), '--ros-args', '-p', 'loops:=2',
                '-p', 'speedup:=20.0', '-p', 'publish_clock:=true', '-p', 'start_delay:=0.2',
                '-p', 'wait_for_subscribers:=1'], tmp_path / 'driver.log')
    env = None
    try:
        end = time.monotonic() + 30
        while time.monotonic() < end and drv.popen.poll() is None:
            if env is None:
                try:
                    env = _environ(drv.popen.pid)
                except (OSError, ValueError):
                    pass
            ex.spin_once(timeout_sec=0.05)
        rc = drv.wait(5)
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
    finally:
        drv.stop()
        ex.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)

    # self-check datagrams: to this machine's own address on each interface, nowhere else
    token = b'RTPS\x02\x03' + b'str-loopback-selfcheck-' + os.urandom(6).hex().encode()
    sent = {}
    for name in ifaces:
        addr = _ipv4_of(name)
        if addr is None:
            continue
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            rx.bind((addr, 0))
            rx.settimeout(2.0)
            tx.sendto(token, rx.getsockname())
            assert rx.recv(1024) == token, f'self-check datagram to {addr} not delivered'
            sent[name] = addr
        finally:
            rx.close()
            tx.close()
    time.sleep(0.3)
    stats = cap.stop()
    assert cap.error is None, f'capture thread failed: {cap.error!r}'

    # a real exchange took place while capturing
    assert rc == 0, drv.output()[-2000:]
    assert steps == list(range(SAMPLES)), f'received {len(steps)} of {SAMPLES} samples'
    # the spawned process ran with discovery restricted to the local host
    assert env is not None, 'could not read the environment of the driver process'
    assert env.get('ROS_AUTOMATIC_DISCOVERY_RANGE') == 'LOCALHOST', env.get(
        'ROS_AUTOMATIC_DISCOVERY_RANGE')
    assert env.get('ROS_DOMAIN_ID') == str(domain)

    # each socket was bound where we think, and the kernel dropped nothing it captured
    for name, (packets, drops, bound) in stats.items():
        assert bound == name, (name, bound)
        assert drops == 0, f'{name}: {drops} of {packets} frames dropped by the capture'

    # positive control: the same parser, on lo, saw the RTPS traffic of this exchange
    lo_rtps = [p for _, p in cap.udp['lo'] if is_dds(p, ports) and token not in p[4]]
    assert len(lo_rtps) >= 10, f'only {len(lo_rtps)} RTPS datagrams on lo: capture broken?'
    assert any(p[4].startswith(b'RTPS') for p in lo_rtps)

    # self-check: every datagram we sent to our own address was captured and flagged
    captured_on = {}
    for name in ifaces + ['lo']:
        for _, p in cap.udp[name]:
            if p[4].startswith(token[:40]) and is_dds(p, ports):
                captured_on.setdefault(p[1], set()).add(name)
    for name, addr in sent.items():
        assert addr in captured_on, f'self-check datagram to {addr} ({name}) not captured'

    print(f'\n[loopback] domain {domain}; frames per interface {cap.frames}; '
          f'down {sorted(cap.down)}; '
          f'{len(lo_rtps)} RTPS datagrams on lo; self-check to {sent} captured on '
          f'{ {a: sorted(n) for a, n in captured_on.items()} }')
    # the verdict: nothing DDS-like on any non-loopback interface
    leaks = {name: [p for _, p in cap.udp[name] if is_dds(p, ports) and token not in p[4]]
             for name in ifaces}
    report = {n: [f'{s}:{sp} -> {d}:{dp} {pl[:8]!r}' for s, d, sp, dp, pl in v[:5]]
              for n, v in leaks.items() if v}
    assert not report, f'DDS traffic off the loopback (domain {domain}): {report}'
    # (a fragmented RTPS datagram needs no extra check: its first fragment carries the UDP
    # header and the b'RTPS' magic, and that fragment is on the same interface)


def _frame(src, dst, sport, dport, payload, frag_offset=0):
    ip = struct.pack('!BBHHHBBH4s4s', 0x45, 0, 20 + 8 + len(payload), 1, frag_offset, 64, 17,
                     0, socket.inet_aton(src), socket.inet_aton(dst))
    udp = struct.pack('!HHHH', sport, dport, 8 + len(payload), 0)
    return b'\x02' * 6 + b'\x04' * 6 + b'\x08\x00' + ip + udp + payload


def test_classifier_flags_dds_and_nothing_else():
    """The parser/classifier used above, on synthetic frames (no traffic sent)."""
    ports = _dds_ports(42)
    rtps = _frame('192.0.2.2', '192.0.2.9', 40000, 50000, b'RTPS\x02\x03' + bytes(14))
    assert is_dds(parse_udp(rtps), ports)                       # magic on any port
    spdp = _frame('192.0.2.2', '239.255.0.1', 40000, 7400 + 250 * 42, b'x' * 8)
    assert is_dds(parse_udp(spdp), ports)                       # group and port
    assert is_dds(parse_udp(_frame('192.0.2.2', '192.0.2.9', 40001, 17911, b'')), ports)
    assert is_dds(parse_udp(_frame('192.0.2.2', '192.0.2.9', 7410, 50000, b'')), ports)
    vlan = rtps[:12] + b'\x81\x00\x00\x05' + rtps[12:]
    assert is_dds(parse_udp(vlan), ports)
    dns_reply = _frame('10.255.255.53', '192.0.2.2', 53, 17911, b'\x12\x34')
    assert not is_dds(parse_udp(dns_reply), ports)
    assert not is_dds(parse_udp(_frame('192.0.2.2', '192.0.2.9', 40000, 50000, b'hi')), ports)
    frag = parse_udp(_frame('192.0.2.2', '192.0.2.9', 1, 2, b'RTPS', frag_offset=185))
    assert frag[2:4] == (-1, -1) and not is_dds(frag, ports)
    tcp = bytearray(rtps)
    tcp[14 + 9] = 6
    assert parse_udp(bytes(tcp)) is None


# ------------------------------------------------------------------ socket bindings

PROFILE = pathlib.Path(__file__).resolve().parents[2] / 'src' / 'str_driver' / 'config' / \
    'fastdds_localhost.xml'


def _udp_sockets(pid: int) -> list[tuple[str, int]]:
    """(local address, port) of every IPv4/IPv6 UDP socket the process holds (/proc)."""
    inodes = set()
    for fd in os.listdir(f'/proc/{pid}/fd'):
        try:
            target = os.readlink(f'/proc/{pid}/fd/{fd}')
        except OSError:
            continue
        if target.startswith('socket:['):
            inodes.add(target[8:-1])
    out = []
    for table, fam in (('udp', socket.AF_INET), ('udp6', socket.AF_INET6)):
        try:
            lines = open(f'/proc/{pid}/net/{table}').read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if f[9] not in inodes:
                continue
            hexaddr, hexport = f[1].split(':')
            raw = bytes.fromhex(hexaddr)
            if fam == socket.AF_INET:
                addr = socket.inet_ntop(fam, raw[::-1])
            else:
                addr = socket.inet_ntop(fam, b''.join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
            out.append((addr, int(hexport, 16)))
    return out


def _ephemeral_low() -> int:
    return int(open('/proc/sys/net/ipv4/ip_local_port_range').read().split()[0])


@pytest.fixture
def running_driver(tmp_path):
    env = dict(os.environ)
    assert env.get('ROS_AUTOMATIC_DISCOVERY_RANGE') == 'LOCALHOST'
    p = Proc([executable('str_driver', 'driver'), '--ros-args', '-p', 'loops:=0'],
             tmp_path / 'driver.log', env=env)
    try:
        deadline = time.monotonic() + 20
        socks = []
        while time.monotonic() < deadline and p.alive():
            socks = _udp_sockets(p.popen.pid)
            if len(socks) >= 3 and any(port >= 7400 for _, port in socks):
                break
            time.sleep(0.2)
        time.sleep(1.0)            # discovery sockets are all open by now
        assert p.alive(), p.output()
        yield p
    finally:
        p.stop()


def test_profile_set_by_env_with_localhost(running_driver):
    env = open(f'/proc/{running_driver.popen.pid}/environ', 'rb').read().split(b'\0')
    assert f'FASTRTPS_DEFAULT_PROFILES_FILE={PROFILE}'.encode() in env, \
        'scripts/env.sh must set the loopback profile when the range is LOCALHOST'


def test_dds_receive_sockets_bound_to_loopback(running_driver):
    """Every socket on a fixed (non-ephemeral) port, i.e. every socket a DDS peer is told
    to send to (the domain's discovery and user unicast ports), is on 127.0.0.1."""
    domain = int(os.environ['ROS_DOMAIN_ID'])
    socks = _udp_sockets(running_driver.popen.pid)
    low = _ephemeral_low()
    fixed = [(a, p) for a, p in socks if p < low]
    rtps = 7400 + 250 * domain
    assert any(rtps + 10 <= p < rtps + 250 for _, p in fixed), \
        f'no unicast socket on the DDS ports of domain {domain}: {socks}'
    off = [(a, p) for a, p in fixed if a != '127.0.0.1']
    assert not off, f'DDS sockets not on loopback: {off} (all: {socks})'


@pytest.mark.xfail(strict=True, reason='for LOCALHOST, rmw_fastrtps (Jazzy) adds its own UDPv4 '
                   'transport (no whitelist) beside the profile\'s; Fast DDS opens its two '
                   'send-only sockets on 0.0.0.0 and the external address (docs/hardening.md)')
def test_all_udp_sockets_bound_to_loopback(running_driver):
    socks = _udp_sockets(running_driver.popen.pid)
    assert all(a == '127.0.0.1' for a, _ in socks), socks


# ------------------------------------------------------------------ network namespaces

LISTENER = r'''
import sys, time, rclpy
from std_msgs.msg import String
rclpy.init()
n = rclpy.create_node('ns_listener')
got = []
n.create_subscription(String, 'str/netns_probe', lambda m: got.append(m.data), 10)
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    rclpy.spin_once(n, timeout_sec=0.1)
print('RECEIVED', len(got), flush=True)
'''

TALKER = r'''
import sys, time, rclpy
from std_msgs.msg import String
rclpy.init()
n = rclpy.create_node('ns_talker')
pub = n.create_publisher(String, 'str/netns_probe', 10)
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    pub.publish(String(data='intruder'))
    rclpy.spin_once(n, timeout_sec=0.05)
'''


def _ip(*args, check=True):
    return subprocess.run(['ip', *args], capture_output=True, text=True, check=check)


@pytest.fixture
def two_hosts():
    """hostA (10.77.x.1) and hostB (10.77.x.2) joined by a veth pair; removed afterwards."""
    import shutil
    if os.geteuid() != 0 or shutil.which('ip') is None:
        pytest.skip('needs root and iproute2 for network namespaces')
    tag = f'{os.getpid() % 10000}'
    a, b = f'strA{tag}', f'strB{tag}'
    sub = 10 + os.getpid() % 200
    r = _ip('netns', 'add', a, check=False)
    if r.returncode != 0:
        pytest.skip(f'ip netns add not permitted here: {r.stderr.strip()}')
    try:
        _ip('netns', 'add', b)
        _ip('link', 'add', f'va{tag}', 'type', 'veth', 'peer', 'name', f'vb{tag}')
        _ip('link', 'set', f'va{tag}', 'netns', a)
        _ip('link', 'set', f'vb{tag}', 'netns', b)
        _ip('-n', a, 'addr', 'add', f'10.77.{sub}.1/24', 'dev', f'va{tag}')
        _ip('-n', b, 'addr', 'add', f'10.77.{sub}.2/24', 'dev', f'vb{tag}')
        for ns, dev in ((a, f'va{tag}'), (b, f'vb{tag}')):
            _ip('-n', ns, 'link', 'set', dev, 'up')
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
        yield a, b, f'10.77.{sub}.1'
    finally:
        _ip('netns', 'del', a, check=False)
        _ip('netns', 'del', b, check=False)


def _in_ns(ns, code, seconds, env, log):
    import sys
    return subprocess.Popen(['ip', 'netns', 'exec', ns, sys.executable, '-c', code,
                             str(seconds)], env=env, stdout=log, stderr=subprocess.STDOUT)


def _exchange(tmp_path, two_hosts, graph_env, intruder_env, seconds=6.0) -> int:
    a, b, _ = two_hosts
    with open(tmp_path / 'listener.log', 'w') as la, open(tmp_path / 'talker.log', 'w') as lb:
        lis = _in_ns(a, LISTENER, seconds, graph_env, la)
        time.sleep(0.5)
        tlk = _in_ns(b, TALKER, seconds - 1.0, intruder_env, lb)
        try:
            lis.wait(timeout=seconds + 30)
            tlk.wait(timeout=30)
        finally:
            for p in (lis, tlk):
                if p.poll() is None:
                    p.kill()
    out = (tmp_path / 'listener.log').read_text()
    assert 'RECEIVED' in out, out + (tmp_path / 'talker.log').read_text()
    return int(out.split('RECEIVED')[1].split()[0])


def test_publisher_in_other_namespace_cannot_reach_localhost_graph(tmp_path, two_hosts):
    """The graph in hostA runs as env.sh sets it (LOCALHOST + loopback profile). A hostile
    publisher in hostB, with SUBNET discovery and hostA's address as a static peer, gets
    nothing across; positive control: the same publisher does reach a SUBNET graph."""
    _, _, addr_a = two_hosts
    base = {k: v for k, v in os.environ.items()
            if k not in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')}
    intruder = dict(base, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET', ROS_STATIC_PEERS=addr_a)
    open_graph = dict(base, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET')
    assert _exchange(tmp_path, two_hosts, open_graph, intruder) > 0, \
        'positive control failed: the intruder does not even reach a SUBNET graph'
    closed = dict(base, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                  FASTRTPS_DEFAULT_PROFILES_FILE=str(PROFILE),
                  FASTDDS_DEFAULT_PROFILES_FILE=str(PROFILE))
    assert _exchange(tmp_path, two_hosts, closed, intruder) == 0
