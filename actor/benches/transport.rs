//! Actor → learner transport: transitions per second and one-way latency of the real
//! `wire::Transition` over iceoryx2 (`core::shm`, lossless settings, with the learner's copy
//! and validation) against the same content over a tonic gRPC client stream on loopback
//! (`bench-proto/fairgne/bench/v1/bench.proto`, crate `fairgne-bench-proto`, with encoding, decoding and the same validation), in one
//! run. The receiver ("learner") is a second process: this binary re-executed.
//!
//! ```text
//! cargo bench -p fairgne-actor --bench transport [-- --n 500000 --latency-n 20000 --rate 10000 --reps 3 --batches 1,8,16]
//! ```
//!
//! `FAIRGNE_BENCH_BUFFER=N` sets the subscriber buffer (default: the learner's, 64);
//! `--only iox` (or `grpc`, or `ring`) runs that path's throughput alone, for a profiler.
//!
//! * throughput: the sender pushes `--n` messages as fast as it can; the first tenth warm
//!   up, rate = the other 0.9 n / (send of message n/10 → receipt of the last), and no
//!   side reads the clock per message (see `Recorder`). Over iceoryx2 it publishes them `K`
//!   to a sample for every `K` of `--batches` with `send_batch`, straight from where they
//!   lie, as an actor with `K` environments publishes a round from its buffer (1: an actor
//!   with one environment, every transition its own sample). Over
//!   gRPC the same batching: `K` transitions to a stream message (`StreamBatches`; 1:
//!   `Stream`), on a connection tuned for bulk streaming (8 MiB HTTP/2 windows, no Nagle);
//!   and, once per rep, one message per transition with tonic's defaults;
//! * ceiling: the same messages, `K` to a slot, through a bare ring of 16 slots between
//!   two threads of this process, the consumer doing exactly the iceoryx2 receiver's work
//!   (copy out, validate, record). No transport does less and still hands the learner a
//!   validated copy, so this is what moving these bytes between two cores costs here;
//! * latency: the sender paces `--latency-n` messages at `--rate` per second, one per
//!   sample; each carries its send time (CLOCK_REALTIME ns, in the `episode_id` field,
//!   which the receiver does not otherwise need here), the receiver subtracts it from its
//!   receive time.
//!
//! The iceoryx2 receiver busy-polls (as a learner between updates does); the gRPC receiver
//! is tokio's event-driven stream.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};
use fairgne_bench_proto::v1::transition_bench_client::TransitionBenchClient;
use fairgne_bench_proto::v1::transition_bench_server::{TransitionBench, TransitionBenchServer};
use fairgne_bench_proto::v1::{StreamSummary, TransitionBatch, TransitionMsg};
use fairgne_core::shutdown::Shutdown;
use fairgne_hospital::{Hospital, Scenario};
use fairgne_transport::shm::{self, ShmConfig, TransitionPublisher, TransitionSubscriber};
use fairgne_transport::wire::{Dims, MAX_OBS, N_ACTIONS, N_AGENTS, Transition};

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn dims() -> Dims {
    static DIMS: std::sync::OnceLock<Dims> = std::sync::OnceLock::new();
    *DIMS.get_or_init(|| {
        let s = Scenario::default();
        Dims::new(s.obs_dim(), s.state_dim()).expect("the default scenario fits the wire")
    })
}

/// 64 real transitions from hospital rounds under a fixed pseudo-random masked policy.
fn sample_messages() -> Vec<Transition> {
    let scenario = Scenario::default();
    let d = dims();
    let mut env = Hospital::new(scenario).expect("default scenario");
    let mut rng = fairgne_core::rng::Rng::seed_from_u64(7);
    let mut out = Vec::new();
    let mut episode = 0;
    while out.len() < 64 {
        let mut m = Transition::new(1, episode, env.t(), d);
        for a in 0..N_AGENTS {
            env.write_obs(a, m.obs_mut(a));
            m.set_avail(a, &env.avail_actions(a));
        }
        env.write_state(m.state_mut());
        let mut actions = [0usize; N_AGENTS];
        for (a, act) in actions.iter_mut().enumerate() {
            *act = rng.choose_set(&env.avail_actions(a)).unwrap_or(0);
            m.actions[a] = *act as u8;
        }
        let o = env.step(actions).expect("valid actions");
        m.reward = o.reward;
        m.jfi = o.jfi;
        m.gini = o.gini;
        m.workloads = o.workloads;
        m.set_flag(fairgne_transport::wire::flags::ACTIVE, o.active());
        m.set_flag(fairgne_transport::wire::flags::TERMINATED, o.terminated);
        m.set_flag(fairgne_transport::wire::flags::TRUNCATED, o.truncated);
        m.set_flag(fairgne_transport::wire::flags::SUCCESS, o.success);
        out.push(m);
        if o.done() {
            env.reset();
            episode += 1;
        }
    }
    out
}

fn to_msg(m: &Transition) -> TransitionMsg {
    let od = m.obs_dim as usize;
    let mut obs = Vec::with_capacity(N_AGENTS * od);
    for a in 0..N_AGENTS {
        obs.extend_from_slice(m.obs(a));
    }
    TransitionMsg {
        magic: m.magic,
        schema_version: m.schema_version,
        episode_id: m.episode_id,
        policy_version: m.policy_version,
        lambda_version: m.lambda_version,
        reward: m.reward,
        jfi: m.jfi,
        gini: m.gini,
        actor_id: m.actor_id,
        t: m.t,
        flags: m.flags,
        obs_dim: m.obs_dim,
        state_dim: m.state_dim,
        env_index: m.env_index,
        workloads: m.workloads.to_vec(),
        actions: m.actions.to_vec(),
        avail: m.avail.iter().flatten().copied().collect(),
        obs,
        state: m.state().to_vec(),
    }
}

fn from_msg(p: &TransitionMsg, expect: Dims) -> Result<Transition> {
    let od = p.obs_dim as usize;
    if od != expect.obs_dim
        || p.obs.len() != N_AGENTS * od
        || p.state.len() != expect.state_dim
        || p.actions.len() != N_AGENTS
        || p.avail.len() != N_AGENTS * N_ACTIONS
        || p.workloads.len() != N_AGENTS
    {
        bail!("wrong lengths");
    }
    let mut m = Transition::new(p.actor_id, p.episode_id, p.t, expect);
    m.magic = p.magic;
    m.schema_version = p.schema_version;
    m.policy_version = p.policy_version;
    m.lambda_version = p.lambda_version;
    m.reward = p.reward;
    m.jfi = p.jfi;
    m.gini = p.gini;
    m.flags = p.flags;
    m.env_index = p.env_index;
    m.workloads.copy_from_slice(&p.workloads);
    m.actions.copy_from_slice(&p.actions);
    for a in 0..N_AGENTS {
        m.avail[a].copy_from_slice(&p.avail[a * N_ACTIONS..(a + 1) * N_ACTIONS]);
        m.obs[a][..od].copy_from_slice(&p.obs[a * od..(a + 1) * od]);
    }
    m.state_mut().copy_from_slice(&p.state);
    debug_assert!(od <= MAX_OBS);
    m.validate(expect)?;
    Ok(m)
}

/// What a receiver measured.
#[derive(Debug, Clone, Copy)]
struct Measured {
    count: u64,
    /// Messages between the two clock readings (all but the warm-up).
    timed: u64,
    first_send_ns: u64,
    last_recv_ns: u64,
    p50_ns: u64,
    p99_ns: u64,
}

impl Measured {
    fn rate(&self) -> f64 {
        self.timed as f64 / ((self.last_recv_ns - self.first_send_ns) as f64 * 1e-9)
    }
}

/// Bookkeeping on the receiving side. A throughput run ([`Timing::Throughput`]) reads the
/// clock twice in all — the sender stamps message [`warmup`]`(n)`, the receiver notes when
/// the last arrives — so per-message clock reads (about 25 ns on each side, as much as a
/// tenth of an iceoryx2 transfer) do not count against either transport, and neither do
/// start-up costs (first touches of the shared memory, connection set-up, cold caches);
/// a paced latency run stamps and times every message.
struct Recorder {
    timing: Timing,
    expect: usize,
    count: usize,
    lat: Vec<u64>,
    first_send: u64,
    last_recv: u64,
}

/// The messages of a throughput run of `n` before the clock starts: a tenth.
fn warmup(n: usize) -> usize {
    n / 10
}

/// What a run measures; the receiver child learns it from `FAIRGNE_BENCH_TIMING`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Timing {
    Throughput,
    Latency,
}

impl Timing {
    fn of(rate: Option<f64>) -> Self {
        if rate.is_some() {
            Self::Latency
        } else {
            Self::Throughput
        }
    }

    /// Whether the sender of `n` messages stamps message `i` with its send time.
    fn stamps(self, i: usize, n: usize) -> bool {
        self == Self::Latency || i == warmup(n)
    }

    fn env(self) -> (&'static str, String) {
        let v = match self {
            Self::Throughput => "throughput",
            Self::Latency => "latency",
        };
        ("FAIRGNE_BENCH_TIMING", v.to_string())
    }

    fn from_env() -> Self {
        match std::env::var("FAIRGNE_BENCH_TIMING").as_deref() {
            Ok("latency") => Self::Latency,
            _ => Self::Throughput,
        }
    }
}

impl Recorder {
    fn new(timing: Timing, expect: usize) -> Self {
        Self {
            timing,
            expect,
            count: 0,
            lat: Vec::with_capacity(if timing == Timing::Latency { expect } else { 0 }),
            first_send: u64::MAX,
            last_recv: 0,
        }
    }

    /// From the child's environment: `FAIRGNE_BENCH_N` messages, `FAIRGNE_BENCH_TIMING`.
    fn from_env() -> Result<Self> {
        let expect = std::env::var("FAIRGNE_BENCH_N")?.parse()?;
        Ok(Self::new(Timing::from_env(), expect))
    }

    fn done(&self) -> bool {
        self.count >= self.expect
    }

    /// `sent_ns`: the message's stamp (meaningful on the first timed message, and on every
    /// one in a latency run).
    fn record(&mut self, sent_ns: u64) {
        self.count += 1;
        match self.timing {
            Timing::Latency => {
                let now = now_ns();
                self.first_send = self.first_send.min(sent_ns);
                self.last_recv = now;
                self.lat.push(now.saturating_sub(sent_ns));
            }
            Timing::Throughput => {
                if self.count == warmup(self.expect) + 1 {
                    self.first_send = sent_ns;
                }
                if self.count == self.expect {
                    self.last_recv = now_ns();
                }
            }
        }
    }

    fn measured(mut self) -> Measured {
        self.lat.sort_unstable();
        let n = self.lat.len();
        let count = self.count as u64;
        let timed = match self.timing {
            Timing::Throughput => count - (warmup(self.expect) as u64).min(count),
            Timing::Latency => count,
        };
        let pick = |q: usize| {
            self.lat
                .get((n * q / 100).min(n.saturating_sub(1)))
                .copied()
                .unwrap_or(0)
        };
        Measured {
            count,
            timed,
            first_send_ns: self.first_send,
            last_recv_ns: self.last_recv,
            p50_ns: pick(50),
            p99_ns: pick(99),
        }
    }

    /// What the receiver child prints; [`parse_result`] reads it back.
    fn line(self) -> String {
        let m = self.measured();
        format!(
            "result {} {} {} {} {} {}",
            m.count, m.timed, m.first_send_ns, m.last_recv_ns, m.p50_ns, m.p99_ns
        )
    }
}

fn parse_result(line: &str) -> Result<Measured> {
    let v: Vec<u64> = line
        .split_whitespace()
        .map(|x| x.parse())
        .collect::<Result<_, _>>()
        .with_context(|| format!("bad result line {line:?}"))?;
    let [count, timed, first_send_ns, last_recv_ns, p50_ns, p99_ns] = v[..] else {
        bail!("bad result line {line:?}");
    };
    Ok(Measured {
        count,
        timed,
        first_send_ns,
        last_recv_ns,
        p50_ns,
        p99_ns,
    })
}

/// The learner's shm settings; `FAIRGNE_BENCH_BUFFER` overrides the subscriber buffer
/// (the receiver child inherits it).
fn shm_defaults() -> ShmConfig {
    let mut cfg = ShmConfig::default();
    if let Some(b) = std::env::var("FAIRGNE_BENCH_BUFFER")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        cfg.buffer_size = b;
    }
    cfg
}

// ---- receivers (the child process) ----

fn iox_receiver() -> Result<()> {
    let cfg = ShmConfig {
        prefix: std::env::var("FAIRGNE_BENCH_PREFIX")?,
        ..shm_defaults()
    };
    let node = shm::create_node("fairgne-bench-learner")?;
    let mut sub = TransitionSubscriber::open(&node, &cfg, dims())?;
    println!("ready");
    let mut rec = Recorder::from_env()?;
    while !rec.done() {
        let got = sub.poll(1024, |m| rec.record(m.episode_id))?;
        if got.samples == 0 {
            std::hint::spin_loop();
        }
    }
    if sub.stats().invalid != 0 {
        bail!("{} invalid messages", sub.stats().invalid);
    }
    println!("{}", rec.line());
    Ok(())
}

struct BenchServer {
    done: tokio::sync::mpsc::Sender<String>,
    timing: Timing,
    /// Messages the stream will carry (the throughput clock stops at the last).
    expect: usize,
}

/// The receiving side of one gRPC transition: decode, validate, record.
fn take(rec: &mut Recorder, msg: &TransitionMsg) -> Result<(), tonic::Status> {
    let m = from_msg(msg, dims()).map_err(|e| tonic::Status::invalid_argument(e.to_string()))?;
    rec.record(m.episode_id);
    Ok(())
}

impl BenchServer {
    async fn summary(&self, rec: Recorder) -> tonic::Response<StreamSummary> {
        let received = rec.count as u64;
        let _ = self.done.send(rec.line()).await;
        tonic::Response::new(StreamSummary { received })
    }
}

#[tonic::async_trait]
impl TransitionBench for BenchServer {
    async fn stream(
        &self,
        request: tonic::Request<tonic::Streaming<TransitionMsg>>,
    ) -> Result<tonic::Response<StreamSummary>, tonic::Status> {
        let mut stream = request.into_inner();
        let mut rec = Recorder::new(self.timing, self.expect);
        while let Some(msg) = stream.message().await? {
            take(&mut rec, &msg)?;
        }
        Ok(self.summary(rec).await)
    }

    async fn stream_batches(
        &self,
        request: tonic::Request<tonic::Streaming<TransitionBatch>>,
    ) -> Result<tonic::Response<StreamSummary>, tonic::Status> {
        let mut stream = request.into_inner();
        let mut rec = Recorder::new(self.timing, self.expect);
        while let Some(batch) = stream.message().await? {
            for msg in &batch.transitions {
                take(&mut rec, msg)?;
            }
        }
        Ok(self.summary(rec).await)
    }
}

/// The gRPC baseline's settings: tonic's defaults, or tuned for bulk streaming.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Grpc {
    Defaults,
    /// 8 MiB HTTP/2 flow-control windows and no Nagle. With tonic's default windows (64 KiB)
    /// a stream of 1.8 KB messages waits on window updates: tuned, it runs about 2× faster
    /// (and batched messages 10×).
    Tuned,
}

const GRPC_WINDOW: u32 = 8 << 20;

impl Grpc {
    fn from_env() -> Self {
        match std::env::var("FAIRGNE_BENCH_GRPC").as_deref() {
            Ok("defaults") => Self::Defaults,
            _ => Self::Tuned,
        }
    }

    fn env(self) -> (&'static str, String) {
        let v = if self == Self::Defaults {
            "defaults"
        } else {
            "tuned"
        };
        ("FAIRGNE_BENCH_GRPC", v.to_string())
    }

    fn server(self) -> tonic::transport::Server {
        let server = tonic::transport::Server::builder();
        match self {
            Self::Defaults => server,
            Self::Tuned => server
                .tcp_nodelay(true)
                .initial_stream_window_size(GRPC_WINDOW)
                .initial_connection_window_size(GRPC_WINDOW),
        }
    }

    async fn client(self, url: String) -> Result<TransitionBenchClient<tonic::transport::Channel>> {
        let endpoint = tonic::transport::Endpoint::from_shared(url)?;
        let endpoint = match self {
            Self::Defaults => endpoint,
            Self::Tuned => endpoint
                .tcp_nodelay(true)
                .initial_stream_window_size(GRPC_WINDOW)
                .initial_connection_window_size(GRPC_WINDOW),
        };
        Ok(TransitionBenchClient::new(endpoint.connect().await?))
    }
}

fn grpc_receiver() -> Result<()> {
    let expect = std::env::var("FAIRGNE_BENCH_N")?.parse()?;
    let timing = Timing::from_env();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        println!("port {}", listener.local_addr()?.port());
        let (tx, mut rx) = tokio::sync::mpsc::channel(1);
        let server = Grpc::from_env()
            .server()
            .add_service(TransitionBenchServer::new(BenchServer {
                done: tx,
                timing,
                expect,
            }))
            .serve_with_incoming_shutdown(
                tokio_stream::wrappers::TcpListenerStream::new(listener),
                async move {
                    if let Some(line) = rx.recv().await {
                        println!("{line}");
                    }
                    // Let the response go out before the server stops.
                    tokio::time::sleep(Duration::from_millis(50)).await;
                },
            );
        server.await?;
        anyhow::Ok(())
    })
}

// ---- senders (this process) ----

fn spawn_receiver(role: &str, envs: &[(&str, String)]) -> Result<Child> {
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.env("FAIRGNE_BENCH_ROLE", role).stdout(Stdio::piped());
    for (k, v) in envs {
        cmd.env(k, v);
    }
    Ok(cmd.spawn()?)
}

fn read_prefixed(child: &mut Child, prefix: &str) -> Result<String> {
    let mut reader = BufReader::new(child.stdout.as_mut().context("child stdout")?);
    let mut line = String::new();
    loop {
        line.clear();
        if reader.read_line(&mut line)? == 0 {
            bail!("receiver ended without {prefix:?}");
        }
        if let Some(rest) = line.trim_end().strip_prefix(prefix) {
            return Ok(rest.trim().to_string());
        }
    }
}

/// Waits until `deadline`: sleeps while more than 100 µs remain (so a paced sender leaves
/// the CPU to the receiver, as an actor stepping its environments would not spin), then
/// spins the rest (sleeping alone overshoots by the timer slack, ~50 µs).
fn pace(deadline: Instant) {
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return;
        }
        if left > Duration::from_micros(100) {
            std::thread::sleep(left - Duration::from_micros(100));
        } else {
            std::hint::spin_loop();
        }
    }
}

fn iox_run(
    msgs: &[Transition],
    n: usize,
    batch: usize,
    rate: Option<f64>,
    run: usize,
) -> Result<Measured> {
    let cfg = ShmConfig {
        prefix: format!("fairgne-bench/{}-{run}", std::process::id()),
        ..shm_defaults()
    };
    let mut child = spawn_receiver(
        "iox",
        &[
            ("FAIRGNE_BENCH_N", n.to_string()),
            ("FAIRGNE_BENCH_PREFIX", cfg.prefix.clone()),
            Timing::of(rate).env(),
        ],
    )?;
    read_prefixed(&mut child, "ready")?;
    let node = shm::create_node(&shm::actor_node_name(&cfg.prefix, 1))?;
    let mut publisher = TransitionPublisher::open(&node, &cfg, 1, batch, Shutdown::new())?;
    publisher.handshake(dims(), |_| {})?;
    let timing = Timing::of(rate);
    let mut buf = Vec::with_capacity(batch);
    let start = Instant::now();
    for i in (0..n).step_by(batch) {
        if let Some(r) = rate {
            pace(start + Duration::from_secs_f64(i as f64 / r));
        }
        let k = batch.min(n - i);
        publisher.send_batch(messages(msgs, i, k, n, timing, &mut buf))?;
    }
    let result = parse_result(&read_prefixed(&mut child, "result")?)?;
    if !child.wait()?.success() {
        bail!("iceoryx2 receiver failed");
    }
    Ok(result)
}

/// Messages `i..i + k` of a run of `n` that cycles through `msgs`: borrowed where they lie
/// side by side and unstamped (as a round lies in an actor's buffer), else copied into `buf`
/// with their stamps.
fn messages<'a>(
    msgs: &'a [Transition],
    i: usize,
    k: usize,
    n: usize,
    timing: Timing,
    buf: &'a mut Vec<Transition>,
) -> &'a [Transition] {
    let j = i % msgs.len();
    if j + k <= msgs.len() && !(i..i + k).any(|x| timing.stamps(x, n)) {
        return &msgs[j..j + k];
    }
    buf.clear();
    buf.extend((i..i + k).map(|x| message(msgs, x, n, timing)));
    buf
}

/// Message `i` of a run of `n` that cycles through `msgs`, with its send time if `timing`
/// stamps it.
fn message(msgs: &[Transition], i: usize, n: usize, timing: Timing) -> Transition {
    let mut m = msgs[i % msgs.len()];
    if timing.stamps(i, n) {
        m.episode_id = now_ns();
    }
    m
}

/// The same copy out, validation and bookkeeping as the iceoryx2 receiver, over a bare
/// single-producer ring between two threads of this process: what moving these bytes
/// between two cores costs on this machine, without any transport.
fn ring_run(msgs: &[Transition], n: usize, batch: usize) -> Result<Measured> {
    use std::cell::UnsafeCell;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    const SLOTS: usize = 16;
    #[repr(align(128))]
    struct Counter(AtomicU64);
    struct Ring {
        head: Counter,
        tail: Counter,
        slots: Box<[UnsafeCell<Transition>]>,
    }
    // SAFETY: slot `i % SLOTS` is written only by the producer before `head` passes `i`,
    // and read only by the consumer before `tail` passes `i`.
    unsafe impl Sync for Ring {}
    let ring = Arc::new(Ring {
        head: Counter(AtomicU64::new(0)),
        tail: Counter(AtomicU64::new(0)),
        slots: (0..SLOTS * batch)
            .map(|_| UnsafeCell::new(Transition::new(0, 0, 0, dims())))
            .collect(),
    });
    let samples = n.div_ceil(batch);
    let producer = {
        let ring = Arc::clone(&ring);
        let msgs = msgs.to_vec();
        std::thread::spawn(move || {
            let mut buf = Vec::with_capacity(batch);
            for s in 0..samples {
                while s as u64 - ring.tail.0.load(Ordering::Acquire) >= SLOTS as u64 {
                    std::hint::spin_loop();
                }
                let i = s * batch;
                let round = messages(&msgs, i, batch.min(n - i), n, Timing::Throughput, &mut buf);
                // SAFETY: see `Ring`; one copy, as into an iceoryx2 sample.
                unsafe {
                    let slot = UnsafeCell::raw_get(ring.slots.as_ptr().add((s % SLOTS) * batch));
                    slot.copy_from_nonoverlapping(round.as_ptr(), round.len());
                }
                ring.head.0.store(s as u64 + 1, Ordering::Release);
            }
        })
    };
    let mut rec = Recorder::new(Timing::Throughput, n);
    let mut scratch = Box::new(Transition::new(0, 0, 0, dims()));
    let d = dims();
    for s in 0..samples {
        while ring.head.0.load(Ordering::Acquire) <= s as u64 {
            std::hint::spin_loop();
        }
        let (base, len) = ((s % SLOTS) * batch, batch.min(n - s * batch));
        for k in 0..len {
            // SAFETY: see `Ring`.
            unsafe {
                if k + 1 < len {
                    (*ring.slots[base + k + 1].get()).prefetch();
                }
                std::ptr::copy_nonoverlapping(ring.slots[base + k].get(), &mut *scratch, 1);
            }
            scratch.validate(d)?;
            rec.record(scratch.episode_id);
        }
        ring.tail.0.store(s as u64 + 1, Ordering::Release);
    }
    producer.join().expect("producer thread");
    Ok(rec.measured())
}

/// `batch` = 1: every transition its own stream message (`Stream`); more: `batch` to a
/// message (`StreamBatches`).
fn grpc_run(
    msgs: &[Transition],
    n: usize,
    batch: usize,
    rate: Option<f64>,
    grpc: Grpc,
) -> Result<Measured> {
    let timing = Timing::of(rate);
    let mut child = spawn_receiver(
        "grpc",
        &[grpc.env(), timing.env(), ("FAIRGNE_BENCH_N", n.to_string())],
    )?;
    let port = read_prefixed(&mut child, "port")?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let (tx1, rx1) = tokio::sync::mpsc::channel::<TransitionMsg>(1024);
    let (txk, rxk) = tokio::sync::mpsc::channel::<TransitionBatch>(1024);
    // The rollout side is a plain thread handing messages to the runtime, as in the actor.
    let producer = {
        let msgs = msgs.to_vec();
        std::thread::spawn(move || {
            let start = Instant::now();
            let mut staged = Vec::with_capacity(batch);
            for i in 0..n {
                if let Some(r) = rate {
                    pace(start + Duration::from_secs_f64(i as f64 / r));
                }
                let m = message(&msgs, i, n, timing);
                let sent = if batch == 1 {
                    tx1.blocking_send(to_msg(&m)).is_ok()
                } else {
                    staged.push(to_msg(&m));
                    if staged.len() < batch && i + 1 < n {
                        continue;
                    }
                    let transitions = std::mem::replace(&mut staged, Vec::with_capacity(batch));
                    txk.blocking_send(TransitionBatch { transitions }).is_ok()
                };
                if !sent {
                    break;
                }
            }
        })
    };
    let summary = rt.block_on(async {
        let mut client = grpc.client(format!("http://127.0.0.1:{port}")).await?;
        let resp = if batch == 1 {
            drop(rxk);
            client
                .stream(tokio_stream::wrappers::ReceiverStream::new(rx1))
                .await?
        } else {
            drop(rx1);
            client
                .stream_batches(tokio_stream::wrappers::ReceiverStream::new(rxk))
                .await?
        };
        anyhow::Ok(resp.into_inner())
    })?;
    producer.join().expect("producer thread");
    let result = parse_result(&read_prefixed(&mut child, "result")?)?;
    if !child.wait()?.success() || summary.received != n as u64 {
        bail!("grpc receiver failed ({} received)", summary.received);
    }
    Ok(result)
}

/// Per-message CPU cost of the pieces on each path, in this process (ns per message);
/// iceoryx2 with one transition per sample and with `batch`.
fn costs(msgs: &[Transition], batch: usize) -> Result<()> {
    use prost::Message as _;
    let d = dims();
    let reps = 200_000;
    let time = |f: &mut dyn FnMut(usize)| {
        let t = Instant::now();
        for i in 0..reps {
            f(i);
        }
        t.elapsed().as_nanos() as f64 / reps as f64
    };
    let mut sink = 0u64;
    let copy_validate = time(&mut |i| {
        let m = std::hint::black_box(msgs[i % msgs.len()]);
        sink += m.validate(d).is_ok() as u64;
    });
    let encoded: Vec<Vec<u8>> = msgs.iter().map(|m| to_msg(m).encode_to_vec()).collect();
    let encode = time(&mut |i| {
        sink += to_msg(&msgs[i % msgs.len()]).encode_to_vec().len() as u64;
    });
    let decode = time(&mut |i| {
        let p = TransitionMsg::decode(&encoded[i % encoded.len()][..]).expect("decodes");
        sink += from_msg(&p, d).is_ok() as u64;
    });
    // The iceoryx2 path in one thread: publish a round (256 transitions, fewer if the buffer
    // holds fewer samples), then take them (no contention, no waiting): what each side costs
    // the CPU per message.
    let mut iox_cost = |per_sample: usize| -> Result<(f64, f64)> {
        let cfg = ShmConfig {
            prefix: format!("fairgne-bench/costs-{}-{per_sample}", std::process::id()),
            ..shm_defaults()
        };
        let node = shm::create_node("fairgne-bench-costs")?;
        let mut sub = TransitionSubscriber::open(&node, &cfg, d)?;
        let mut publisher = TransitionPublisher::open(&node, &cfg, 1, per_sample, Shutdown::new())?;
        // One thread: no handshake (nobody would answer it); the subscriber's first poll
        // attaches it to the publisher, which is what the handshake proves.
        sub.poll(usize::MAX, |_| {})?;
        let (mut t_send, mut t_recv) = (Duration::ZERO, Duration::ZERO);
        let round = (cfg.buffer_size * per_sample).min(256);
        let mut buf = Vec::with_capacity(per_sample);
        for r in 0..reps / round {
            let t = Instant::now();
            for i in (0..round).step_by(per_sample) {
                let k = per_sample.min(round - i);
                let at = r * round + i;
                publisher.send_batch(messages(
                    msgs,
                    at,
                    k,
                    usize::MAX,
                    Timing::Throughput,
                    &mut buf,
                ))?;
            }
            t_send += t.elapsed();
            let t = Instant::now();
            let mut got = 0;
            while got < round {
                got += sub.poll(round, |m| sink += u64::from(m.t))?.transitions;
            }
            t_recv += t.elapsed();
        }
        let per = |t: Duration| t.as_nanos() as f64 / (reps / round * round) as f64;
        Ok((per(t_send), per(t_recv)))
    };
    let (iox_send, iox_recv) = iox_cost(1)?;
    let (iox_send_b, iox_recv_b) = iox_cost(batch)?;
    std::hint::black_box(sink);

    // The gRPC path in one thread: client and server on one current-thread runtime over
    // loopback TCP, so the wall time is the CPU both ends (and the kernel) spend.
    let grpc_n = 50_000;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let grpc_one_thread = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let (tx, mut rx) = tokio::sync::mpsc::channel(1);
        tokio::spawn(
            Grpc::Tuned
                .server()
                .add_service(TransitionBenchServer::new(BenchServer {
                    done: tx,
                    timing: Timing::Throughput,
                    expect: grpc_n,
                }))
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
        );
        let mut client = Grpc::Tuned.client(format!("http://{addr}")).await?;
        let stream: Vec<TransitionMsg> =
            (0..grpc_n).map(|i| to_msg(&msgs[i % msgs.len()])).collect();
        let t = Instant::now();
        let got = client
            .stream(tokio_stream::iter(stream))
            .await?
            .into_inner();
        let elapsed = t.elapsed();
        let _ = rx.recv().await;
        anyhow::ensure!(got.received == grpc_n as u64, "lost messages");
        anyhow::Ok(elapsed.as_nanos() as f64 / grpc_n as f64)
    })?;
    println!(
        "one thread, per message: iceoryx2 send {iox_send:.0} ns + receive/copy/validate {iox_recv:.0} ns = {:.0} ns; gRPC stream (encode+HTTP/2+TCP+decode+validate) {grpc_one_thread:.0} ns; ratio {:.1}x",
        iox_send + iox_recv,
        grpc_one_thread / (iox_send + iox_recv)
    );
    println!(
        "one thread, per message, {batch} per sample: iceoryx2 send {iox_send_b:.0} ns + receive/copy/validate {iox_recv_b:.0} ns = {:.0} ns",
        iox_send_b + iox_recv_b
    );
    println!(
        "cpu per message: copy+validate alone {copy_validate:.0} ns; gRPC to_msg+encode {encode:.0} ns, decode+from_msg+validate {decode:.0} ns (protobuf only, without HTTP/2)"
    );
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() -> Result<()> {
    // As the binaries do: iceoryx2's warnings (no config file) would bury the figures.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    if let Ok(role) = std::env::var("FAIRGNE_BENCH_ROLE") {
        return match role.as_str() {
            "iox" => iox_receiver(),
            "grpc" => grpc_receiver(),
            other => bail!("unknown role {other}"),
        };
    }
    let (mut n, mut latency_n, mut rate, mut reps) = (500_000usize, 20_000usize, 10_000.0, 3);
    let mut batches = vec![1usize, 8, 16];
    let mut only: Option<String> = None;
    let args: Vec<String> = std::env::args().collect();
    let mut i = 1;
    while i < args.len() {
        let value = || {
            args.get(i + 1)
                .with_context(|| format!("{} needs a value", args[i]))
        };
        match args[i].as_str() {
            "--n" => n = value()?.parse()?,
            "--latency-n" => latency_n = value()?.parse()?,
            "--rate" => rate = value()?.parse()?,
            "--reps" => reps = value()?.parse()?,
            "--batches" => {
                batches = value()?
                    .split(',')
                    .map(|k| k.trim().parse::<usize>())
                    .collect::<Result<_, _>>()
                    .context("--batches takes a comma-separated list of sizes")?;
                if let Some(k) = batches.iter().find(|k| !(1..=shm::MAX_BATCH).contains(k)) {
                    bail!(
                        "--batches: each size must be in 1..={}, got {k}",
                        shm::MAX_BATCH
                    );
                }
            }
            "--only" => only = Some(value()?.clone()),
            _ => {
                i += 1; // `--bench` and other cargo flags
                continue;
            }
        }
        i += 2;
    }
    anyhow::ensure!(
        reps > 0 && n > 0 && latency_n > 0 && rate > 0.0 && !batches.is_empty(),
        "--reps, --n, --latency-n and --rate must be positive, --batches non-empty"
    );
    let msgs = sample_messages();
    println!(
        "transport bench: Transition = {} bytes, protobuf = {} bytes; throughput n = {n}, iceoryx2 batches {batches:?}, latency n = {latency_n} at {rate}/s, {reps} reps",
        std::mem::size_of::<Transition>(),
        prost::Message::encoded_len(&to_msg(&msgs[0])),
    );
    if let Some(path) = only {
        // One path's throughput alone (for a profiler): no costs, no latency, no ratio.
        for rep in 0..reps {
            for &k in &batches {
                let m = match path.as_str() {
                    "iox" => iox_run(&msgs, n, k, None, rep)?,
                    "grpc" => grpc_run(&msgs, n, k, None, Grpc::Tuned)?,
                    "ring" => ring_run(&msgs, n, k)?,
                    other => bail!("--only takes iox, grpc or ring, not {other:?}"),
                };
                println!("rep {rep}: {path} batch {k}: {:.0}/s", m.rate());
            }
        }
        return Ok(());
    }
    costs(&msgs, *batches.iter().max().expect("not empty"))?;
    let mut iox_rate = vec![Vec::new(); batches.len()];
    let mut grpc_rate = vec![Vec::new(); batches.len()];
    let mut ring_rate = vec![Vec::new(); batches.len()];
    let mut grpc_default_rate = Vec::new();
    let (mut iox_p50, mut iox_p99, mut grpc_p50, mut grpc_p99) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut run = 0;
    for rep in 0..reps {
        let g = grpc_run(&msgs, n, 1, None, Grpc::Defaults)?;
        assert_eq!(g.count, n as u64);
        grpc_default_rate.push(g.rate());
        let mut line = format!("rep {rep}: gRPC defaults {:.0}/s", g.rate());
        for (j, &k) in batches.iter().enumerate() {
            let a = iox_run(&msgs, n, k, None, run)?;
            run += 1;
            let b = grpc_run(&msgs, n, k, None, Grpc::Tuned)?;
            let r = ring_run(&msgs, n, k)?;
            assert_eq!((a.count, b.count, r.count), (n as u64, n as u64, n as u64));
            line += &format!(
                " [{k}: iceoryx2 {:.0}/s gRPC {:.0}/s ring {:.0}/s]",
                a.rate(),
                b.rate(),
                r.rate()
            );
            iox_rate[j].push(a.rate());
            grpc_rate[j].push(b.rate());
            ring_rate[j].push(r.rate());
        }
        let c = iox_run(&msgs, latency_n, 1, Some(rate), run)?;
        run += 1;
        let d = grpc_run(&msgs, latency_n, 1, Some(rate), Grpc::Tuned)?;
        println!(
            "{line} | paced p50/p99 µs: iceoryx2 {:.1}/{:.1}  gRPC {:.1}/{:.1}",
            c.p50_ns as f64 / 1e3,
            c.p99_ns as f64 / 1e3,
            d.p50_ns as f64 / 1e3,
            d.p99_ns as f64 / 1e3
        );
        iox_p50.push(c.p50_ns as f64 / 1e3);
        iox_p99.push(c.p99_ns as f64 / 1e3);
        grpc_p50.push(d.p50_ns as f64 / 1e3);
        grpc_p99.push(d.p99_ns as f64 / 1e3);
        assert_eq!(c.count, latency_n as u64);
    }
    let (ip50, ip99) = (median(iox_p50), median(iox_p99));
    let (gp50, gp99) = (median(grpc_p50), median(grpc_p99));
    let gd = median(grpc_default_rate);
    println!("median of {reps}, transitions/s (gRPC tuned: 8 MiB HTTP/2 windows, no Nagle):");
    println!(
        "  throughput  per sample/message  iceoryx2     gRPC tuned   ratio   | vs gRPC tonic defaults ({gd:.0}/s, one per message) | bare ring (ceiling)  iceoryx2/ring"
    );
    for (((k, iox), grpc), ring) in batches.iter().zip(iox_rate).zip(grpc_rate).zip(ring_rate) {
        let (ir, gr, rr) = (median(iox), median(grpc), median(ring));
        println!(
            "              {k:>2}                 {ir:>10.0}   {gr:>10.0}   {:>5.1}x  | {:>5.1}x{:38}| {rr:>10.0}           {:>4.2}",
            ir / gr,
            ir / gd,
            "",
            ir / rr
        );
    }
    println!(
        "  latency p50 (one per sample/message) iceoryx2 {ip50:>7.1} µs   gRPC tuned {gp50:>9.1} µs   ratio {:.1}x",
        gp50 / ip50
    );
    println!(
        "  latency p99 (one per sample/message) iceoryx2 {ip99:>7.1} µs   gRPC tuned {gp99:>9.1} µs   ratio {:.1}x",
        gp99 / ip99
    );
    Ok(())
}
