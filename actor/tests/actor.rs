//! The real `fairgne-actor` binary against a stand-in learner (iceoryx2 ports in this test
//! process) and a stand-in coordinator (a tonic server in this test process).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fairgne_config::QmixConfig;
use fairgne_core::dual::ConstraintAccumulator;
use fairgne_core::rng::Rng;
use fairgne_core::shutdown::Shutdown;
use fairgne_hospital::Scenario;
use fairgne_learner::qmix_learner::QmixLearner;
use fairgne_proto::v1 as pb;
use fairgne_transport::shm::{self, PolicyPublisher, ShmConfig, TransitionSubscriber};
use fairgne_transport::wire::{self, Dims, PolicyHeader, Transition};
use pb::dual_coordinator_server::{DualCoordinator, DualCoordinatorServer};
use tonic::{Request, Response, Status};

const GAMMA: f64 = 0.9;

fn scenario() -> Scenario {
    Scenario {
        extras: false,
        episode_limit: 10,
        ..Scenario::default()
    }
}

fn dims() -> Dims {
    Dims::new(58, 174).unwrap()
}

fn unique(tag: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    format!("{tag}-{}-{nanos}", std::process::id())
}

fn scenario_file() -> PathBuf {
    let p = std::env::temp_dir().join(format!("{}.toml", unique("fairgne-actor-scenario")));
    std::fs::write(&p, "extras = false\nepisode_limit = 10\n").unwrap();
    p
}

fn token_file(text: &str) -> PathBuf {
    let p = std::env::temp_dir().join(unique("fairgne-actor-token"));
    std::fs::write(&p, text).unwrap();
    p
}

fn actor(args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_fairgne-actor"))
        .args(args)
        .args(["--status-every-s", "0"])
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn wait_exit(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let end = Instant::now() + limit;
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        if Instant::now() > end {
            child.kill().unwrap();
            child.wait().unwrap();
            let mut err = String::new();
            if let Some(mut e) = child.stderr.take() {
                use std::io::Read as _;
                let _ = e.read_to_string(&mut err);
            }
            panic!("actor did not exit within {limit:?}; stderr:\n{err}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn stderr_of(child: Child) -> String {
    String::from_utf8_lossy(&child.wait_with_output().unwrap().stderr).into_owned()
}

/// The stand-in learner: publishes `versions` of real initial weights when told to, and
/// collects every transition.
struct FakeLearner {
    stop: Shutdown,
    publish: std::sync::mpsc::Sender<u64>,
    got: Arc<Mutex<Vec<Transition>>>,
    thread: std::thread::JoinHandle<()>,
}

impl FakeLearner {
    fn start(prefix: &str) -> Self {
        let cfg = ShmConfig {
            prefix: prefix.to_string(),
            ..ShmConfig::default()
        };
        let stop = Shutdown::new();
        let (publish, rx) = std::sync::mpsc::channel::<u64>();
        let got = Arc::new(Mutex::new(Vec::new()));
        let thread = {
            let (stop, got) = (stop.clone(), got.clone());
            std::thread::spawn(move || {
                let learner =
                    QmixLearner::new(&QmixConfig::default(), &scenario(), &mut Rng::derive(1, 0));
                let layout = learner.layout.agent.clone();
                let node = shm::create_node("fairgne-test-fake-learner").unwrap();
                let mut sub = TransitionSubscriber::open(&node, &cfg, dims()).unwrap();
                let publisher = PolicyPublisher::open(&node, &cfg, layout.len()).unwrap();
                while !stop.is_requested() {
                    while let Ok(version) = rx.try_recv() {
                        let header = PolicyHeader::for_agent(
                            &layout,
                            version,
                            0,
                            (1.0, 0.05, 50_000),
                            wire::ACT_EPSILON_GREEDY,
                        );
                        publisher.publish(&header, learner.agent_params()).unwrap();
                    }
                    publisher.update_connections().unwrap();
                    sub.poll(1024, |m| got.lock().unwrap().push(*m)).unwrap();
                    std::thread::sleep(Duration::from_micros(200));
                }
                assert_eq!(sub.stats().invalid, 0, "{:?}", sub.last_invalid());
            })
        };
        Self {
            stop,
            publish,
            got,
            thread,
        }
    }

    fn received(&self) -> Vec<Transition> {
        self.got.lock().unwrap().clone()
    }

    /// Transitions grouped by episode id, in arrival order.
    fn episodes(&self) -> BTreeMap<u64, Vec<Transition>> {
        let mut out: BTreeMap<u64, Vec<Transition>> = BTreeMap::new();
        for m in self.received() {
            out.entry(m.episode_id).or_default().push(m);
        }
        out
    }

    fn finish(self) {
        self.stop.request();
        self.thread.join().unwrap();
    }
}

/// The stand-in coordinator: one λ, and reports that fail with UNAVAILABLE `fail_first`
/// times before they are accepted.
#[derive(Clone)]
struct FakeCoordinator {
    accepted: Arc<Mutex<Vec<pb::EpisodeSummary>>>,
    calls: Arc<Mutex<u32>>,
    fail_first: u32,
    /// Reports need `authorization: Bearer <token>`.
    token: &'static str,
}

#[tonic::async_trait]
impl DualCoordinator for FakeCoordinator {
    async fn get_constraint(
        &self,
        _: Request<pb::GetConstraintRequest>,
    ) -> Result<Response<pb::Constraint>, Status> {
        Err(Status::unimplemented("fake"))
    }

    async fn report_episodes(
        &self,
        req: Request<pb::ReportEpisodesRequest>,
    ) -> Result<Response<pb::ReportEpisodesResponse>, Status> {
        let auth = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        if auth != Some(&format!("Bearer {}", self.token)) {
            return Err(Status::unauthenticated("missing or wrong bearer token"));
        }
        let mut calls = self.calls.lock().unwrap();
        *calls += 1;
        if *calls <= self.fail_first {
            return Err(Status::unavailable("fake outage"));
        }
        let episodes = req.into_inner().episodes;
        let n = episodes.len() as u32;
        self.accepted.lock().unwrap().extend(episodes);
        Ok(Response::new(pb::ReportEpisodesResponse {
            accepted: n,
            duplicates: 0,
            lambda: 0.25,
            version: 3,
        }))
    }

    type WatchLambdaStream =
        tokio_stream::wrappers::ReceiverStream<Result<pb::LambdaUpdate, Status>>;

    async fn watch_lambda(
        &self,
        _: Request<pb::WatchLambdaRequest>,
    ) -> Result<Response<Self::WatchLambdaStream>, Status> {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tx.send(Ok(pb::LambdaUpdate {
            lambda: 0.25,
            version: 3,
            tau: 0.85,
            gamma: GAMMA,
            updates: 3,
        }))
        .await
        .unwrap();
        // Keep the stream open for the connection's life.
        tokio::spawn(async move {
            tx.closed().await;
        });
        Ok(Response::new(tokio_stream::wrappers::ReceiverStream::new(
            rx,
        )))
    }

    async fn get_stats(
        &self,
        _: Request<pb::GetStatsRequest>,
    ) -> Result<Response<pb::Stats>, Status> {
        Err(Status::unimplemented("fake"))
    }

    async fn set_tau(
        &self,
        _: Request<pb::SetTauRequest>,
    ) -> Result<Response<pb::SetTauResponse>, Status> {
        Err(Status::unimplemented("fake"))
    }
}

/// Serves `fake` on a thread with its own runtime; returns the address.
fn serve(fake: FakeCoordinator) -> String {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            tx.send(listener.local_addr().unwrap().to_string()).unwrap();
            tonic::transport::Server::builder()
                .add_service(DualCoordinatorServer::new(fake))
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener))
                .await
                .unwrap();
        });
    });
    rx.recv().unwrap()
}

#[test]
fn streams_every_step_and_reports_every_episode_once_through_an_outage() {
    let prefix = unique("fairgne-test/actor");
    let learner = FakeLearner::start(&prefix);
    learner.publish.send(1).unwrap();
    let fake = FakeCoordinator {
        accepted: Arc::default(),
        calls: Arc::default(),
        fail_first: 2,
        token: "s3cret",
    };
    let addr = serve(fake.clone());
    let scenario = scenario_file();
    let token = token_file("s3cret\n");
    let mut child = actor(&[
        "--actor-id",
        "3",
        "--scenario",
        scenario.to_str().unwrap(),
        "--coordinator",
        &addr,
        "--shm-prefix",
        &prefix,
        "--max-episodes",
        "6",
        "--episode-id-base",
        "100",
        "--report-batch",
        "2",
        "--envs",
        "2",
        "--auth-token-file",
        token.to_str().unwrap(),
    ]);
    let st = wait_exit(&mut child, Duration::from_secs(90));
    let log = stderr_of(child);
    assert!(st.success(), "{st}: {log}");
    // The stand-in learner drains what is still in flight.
    std::thread::sleep(Duration::from_millis(300));
    let episodes = learner.episodes();
    learner.finish();

    assert_eq!(
        episodes.keys().copied().collect::<Vec<_>>(),
        (100..106).collect::<Vec<_>>()
    );
    let accepted = fake.accepted.lock().unwrap().clone();
    let mut ids: Vec<u64> = accepted.iter().map(|s| s.episode_id).collect();
    ids.sort_unstable();
    // Retried after the outage, each counted once.
    assert_eq!(ids, (100..106).collect::<Vec<_>>(), "{log}");
    assert!(*fake.calls.lock().unwrap() >= 2 + 3);
    for s in &accepted {
        let msgs = &episodes[&s.episode_id];
        let rounds = msgs.len() - 1;
        // Contiguous t = 0..=T, valid, under policy 1 and λ version 3.
        for (t, m) in msgs.iter().enumerate() {
            assert_eq!(m.validate(dims()), Ok(()));
            assert_eq!((m.t as usize, m.actor_id), (t, 3));
            assert_eq!((m.policy_version, m.lambda_version), (1, 3));
        }
        assert!(msgs[rounds].is_last() && msgs[0].is_first());
        // The summary is the one the transitions imply, with the coordinator's γ.
        let mut acc = ConstraintAccumulator::new(GAMMA);
        let mut ret = 0.0;
        for m in &msgs[..rounds] {
            acc.push(m.jfi, m.active());
            ret += m.reward;
        }
        let (f, a) = acc.sums();
        assert_eq!(s.actor_id, "actor-3");
        assert_eq!(s.length as usize, rounds);
        assert!((s.disc_f_active - f).abs() < 1e-12 && (s.disc_active - a).abs() < 1e-12);
        assert!((s.ret - ret).abs() < 1e-9);
        assert_eq!(s.final_jfi, msgs[rounds].jfi);
        assert_eq!(s.lambda_version, 3);
    }
    // The two environments interleave their episodes on one stream.
    assert!(episodes.values().any(|m| m[0].env_index == 1));
}

#[test]
fn waits_for_weights_and_in_lockstep_for_new_weights_after_each_episode() {
    let prefix = unique("fairgne-test/lockstep");
    let learner = FakeLearner::start(&prefix);
    let scenario = scenario_file();
    let mut child = actor(&[
        "--actor-id",
        "0",
        "--scenario",
        scenario.to_str().unwrap(),
        "--shm-prefix",
        &prefix,
        "--lockstep",
        "--max-episodes",
        "2",
    ]);
    // No weights yet: nothing is played.
    std::thread::sleep(Duration::from_millis(800));
    assert!(learner.received().is_empty());
    assert!(child.try_wait().unwrap().is_none());

    learner.publish.send(1).unwrap();
    let first_done = |l: &FakeLearner| l.received().iter().any(|m| m.is_last());
    let end = Instant::now() + Duration::from_secs(30);
    while !first_done(&learner) && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(first_done(&learner), "first episode never finished");
    // Lockstep: the next episode waits for weights newer than version 1.
    std::thread::sleep(Duration::from_millis(500));
    let eps = learner.episodes();
    assert_eq!(eps.len(), 1, "a second episode started without new weights");

    learner.publish.send(2).unwrap();
    let st = wait_exit(&mut child, Duration::from_secs(30));
    let log = stderr_of(child);
    assert!(st.success(), "{st}: {log}");
    std::thread::sleep(Duration::from_millis(200));
    let eps = learner.episodes();
    learner.finish();
    let versions: Vec<u64> = eps.values().map(|m| m[0].policy_version).collect();
    assert_eq!(versions, [1, 2]);
    assert!(eps.values().all(|m| m.last().unwrap().is_last()));
    // No coordinator: λ version 0.
    assert!(eps.values().flatten().all(|m| m.lambda_version == 0));
}

#[test]
fn sigterm_stops_an_actor_waiting_for_weights() {
    let prefix = unique("fairgne-test/sigterm");
    let scenario = scenario_file();
    let mut child = actor(&[
        "--actor-id",
        "5",
        "--scenario",
        scenario.to_str().unwrap(),
        "--shm-prefix",
        &prefix,
    ]);
    std::thread::sleep(Duration::from_millis(500));
    assert!(child.try_wait().unwrap().is_none());
    let ok = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    let st = wait_exit(&mut child, Duration::from_secs(10));
    let log = stderr_of(child);
    assert!(st.success(), "{st}: {log}");
    assert!(log.contains("SIGTERM"), "{log}");
}

#[test]
fn bad_flags_and_config_exit_non_zero_with_one_clear_line() {
    let mut child = actor(&["--actor-id", "1", "--envs", "0"]);
    assert!(!wait_exit(&mut child, Duration::from_secs(10)).success());
    assert!(stderr_of(child).contains("--envs must be in 1..=64, got 0"));

    let mut child = actor(&[
        "--actor-id",
        "1",
        "--episode-id-base",
        "18446744073709551615",
    ]);
    assert!(!wait_exit(&mut child, Duration::from_secs(10)).success());
    assert!(stderr_of(child).contains(
        "--episode-id-base must be in 0..=4611686018427387903, got 18446744073709551615"
    ));

    let mut child = actor(&["--actor-id", "1", "--shm-buffer", "0"]);
    assert!(!wait_exit(&mut child, Duration::from_secs(10)).success());
    assert!(stderr_of(child).contains("buffer_size must be in 1..=65536, got 0"));

    let bad = std::env::temp_dir().join(format!("{}.toml", unique("fairgne-actor-bad")));
    std::fs::write(&bad, "[scenario]\nepisode_limt = 3\n").unwrap();
    let mut child = actor(&["--actor-id", "1", "--config", bad.to_str().unwrap()]);
    assert!(!wait_exit(&mut child, Duration::from_secs(10)).success());
    let log = stderr_of(child);
    assert!(log.contains("episode_limt"), "{log}");
}

#[test]
fn a_refused_token_stops_the_actor_with_an_error() {
    let prefix = unique("fairgne-test/token");
    let learner = FakeLearner::start(&prefix);
    learner.publish.send(1).unwrap();
    let addr = serve(FakeCoordinator {
        accepted: Arc::default(),
        calls: Arc::default(),
        fail_first: 0,
        token: "right",
    });
    let scenario = scenario_file();
    let token = token_file("wrong");
    let mut child = actor(&[
        "--actor-id",
        "8",
        "--scenario",
        scenario.to_str().unwrap(),
        "--coordinator",
        &addr,
        "--shm-prefix",
        &prefix,
        "--auth-token-file",
        token.to_str().unwrap(),
    ]);
    let st = wait_exit(&mut child, Duration::from_secs(60));
    let log = stderr_of(child);
    learner.finish();
    assert!(!st.success(), "{log}");
    assert!(
        log.contains("the coordinator refused this actor's reports: missing or wrong bearer token"),
        "{log}"
    );
}
