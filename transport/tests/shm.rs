//! The iceoryx2 transport between real processes (the test binary re-executes itself as the
//! peer) and threads: lossless delivery under backpressure, the handshake, policy history,
//! refusal of garbage, shutdown of a blocked send, and recovery from a learner killed with
//! SIGKILL.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fairgne_core::qnet::{AgentDims, AgentLayout};
use fairgne_core::shutdown::Shutdown;
use fairgne_transport::shm::{
    self, PolicyPublisher, PolicySubscriber, ShmConfig, ShmError, TransitionPublisher,
    TransitionSubscriber,
};
use fairgne_transport::wire::{
    ACT_EPSILON_GREEDY, ACT_SAMPLE, Dims, PolicyHeader, Transition, WireError, flags,
};
use iceoryx2::prelude::*;

const DIMS: Dims = Dims {
    obs_dim: 58,
    state_dim: 174,
};
/// Rounds per episode in the streamed test episodes (plus one last message each).
const ROUNDS: u32 = 9;

fn config(test: &str, buffer_size: usize) -> ShmConfig {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    ShmConfig {
        prefix: format!("fairgne-test/{test}-{}-{nanos}", std::process::id()),
        buffer_size,
        cleanup_interval_ms: 50,
        hello_retry_ms: 50,
        ..ShmConfig::default()
    }
}

/// Message `k` of a stream of episodes with `ROUNDS` rounds: episode k / (ROUNDS+1),
/// t = k % (ROUNDS+1), the last one of each episode flagged LAST.
fn message(actor_id: u32, k: u64) -> Transition {
    let per = u64::from(ROUNDS) + 1;
    let t = (k % per) as u32;
    let mut m = Transition::new(actor_id, k / per, t, DIMS);
    for agent in 0..3 {
        m.avail[agent][0] = 1;
        // A tag in [0, 1], the range of every feature (hospital.md §8).
        m.obs_mut(agent)[0] = (k % 1024) as f32 / 1024.0;
    }
    m.state_mut()[0] = t as f32 / 1024.0;
    m.jfi = 1.0;
    if t == ROUNDS {
        m.flags |= flags::LAST | flags::TRUNCATED;
    } else {
        m.reward = -0.01 * f64::from(t);
        if t == ROUNDS - 1 {
            m.flags |= flags::TRUNCATED;
        }
    }
    m
}

/// Kills the whole test process if a test hangs (a blocked send that never returns), so the
/// failure is visible instead of a stuck CI job.
fn watchdog(limit: Duration) {
    std::thread::spawn(move || {
        std::thread::sleep(limit);
        eprintln!("watchdog: test did not finish within {limit:?}");
        std::process::abort();
    });
}

fn spawn_child(role: &str, cfg: &ShmConfig, extra: &[(&str, String)]) -> Child {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args([
        "--exact",
        "child_entry",
        "--ignored",
        "--nocapture",
        "--test-threads=1",
    ])
    .env("FAIRGNE_SHM_CHILD", role)
    .env("FAIRGNE_SHM_PREFIX", &cfg.prefix)
    .env("FAIRGNE_SHM_BUFFER", cfg.buffer_size.to_string())
    .stdout(Stdio::piped());
    for (k, v) in extra {
        cmd.env(k, v);
    }
    cmd.spawn().unwrap()
}

/// Reads the child's stdout until a line containing `prefix`, returning what follows it.
fn read_line_starting(child: &mut Child, prefix: &str) -> String {
    let out = child.stdout.as_mut().unwrap();
    let mut reader = BufReader::new(out);
    let mut line = String::new();
    let mut seen = String::new();
    loop {
        line.clear();
        if reader.read_line(&mut line).unwrap() == 0 {
            panic!("child ended without printing {prefix:?}; it printed:\n{seen}");
        }
        seen.push_str(&line);
        // libtest may print "test child_entry ... " in front of the child's first line.
        if let Some(at) = line.find(prefix) {
            return line[at + prefix.len()..].trim_end().to_string();
        }
    }
}

/// The peer process: run only when re-executed by a test (`FAIRGNE_SHM_CHILD` set).
#[test]
#[ignore = "helper process for the other tests"]
fn child_entry() {
    let Ok(role) = std::env::var("FAIRGNE_SHM_CHILD") else {
        return;
    };
    let cfg = ShmConfig {
        prefix: std::env::var("FAIRGNE_SHM_PREFIX").unwrap(),
        buffer_size: std::env::var("FAIRGNE_SHM_BUFFER")
            .unwrap()
            .parse()
            .unwrap(),
        hello_retry_ms: 50,
        ..ShmConfig::default()
    };
    match role.as_str() {
        // Sends N messages as actor 3 after the handshake, then reports its counts.
        "publisher" => {
            let n: u64 = std::env::var("FAIRGNE_SHM_N").unwrap().parse().unwrap();
            let node = shm::create_node(&shm::actor_node_name(&cfg.prefix, 3)).unwrap();
            let mut publisher =
                TransitionPublisher::open(&node, &cfg, 3, 5, Shutdown::new()).unwrap();
            publisher.handshake(DIMS, |_| {}).unwrap();
            // Sends alone and rounds of 2 to 7 (5 + 2 in two samples: max_batch is 5).
            let mut k = 0;
            for size in (1..=7).cycle() {
                if k >= n {
                    break;
                }
                let round: Vec<_> = (k..n.min(k + size)).map(|k| message(3, k)).collect();
                if size == 1 {
                    assert_eq!(publisher.send(&round[0]).unwrap(), 1);
                } else {
                    assert_eq!(publisher.send_batch(&round).unwrap(), Some(1));
                }
                k += round.len() as u64;
            }
            let (sent, undelivered) = publisher.counts();
            println!("counts {sent} {undelivered}");
        }
        // A learner that answers handshakes but never takes a transition, until killed.
        "stalled-learner" => {
            let node = shm::create_node("fairgne-test-stalled-learner").unwrap();
            let mut subscriber = TransitionSubscriber::open(&node, &cfg, DIMS).unwrap();
            println!("ready");
            loop {
                subscriber.poll(0, |_| {}).unwrap();
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        other => panic!("unknown child role {other}"),
    }
}

#[test]
fn lossless_stream_between_processes_under_backpressure() {
    watchdog(Duration::from_secs(120));
    // A buffer of 8 against 5000 messages: the publisher blocks hundreds of times.
    let cfg = config("lossless", 8);
    let node = shm::create_node("fairgne-test-learner").unwrap();
    let mut subscriber = TransitionSubscriber::open(&node, &cfg, DIMS).unwrap();
    let n: u64 = 5000;
    let mut child = spawn_child("publisher", &cfg, &[("FAIRGNE_SHM_N", n.to_string())]);

    let mut got: Vec<Transition> = Vec::new();
    let started = Instant::now();
    while (got.len() as u64) < n && started.elapsed() < Duration::from_secs(60) {
        subscriber.poll(64, |m| got.push(*m)).unwrap();
        // Slower than the publisher, so its buffer fills and it must wait.
        std::thread::sleep(Duration::from_micros(200));
    }
    let counts = read_line_starting(&mut child, "counts ");
    assert!(child.wait().unwrap().success());

    assert_eq!(counts, format!("{n} 0"), "sent, sent to nobody");
    assert_eq!(got.len() as u64, n);
    // In order, none lost or duplicated, contents intact.
    for (k, m) in got.iter().enumerate() {
        assert_eq!(*m, message(3, k as u64), "message {k}");
    }
    let stats = subscriber.stats();
    assert_eq!((stats.valid, stats.invalid), (n, 0));
    assert_eq!(stats.handshakes_accepted, 1);
}

#[test]
fn batches_keep_order_and_split_at_max_batch() {
    let cfg = config("batch", 16);
    let node = shm::create_node("fairgne-test-batch").unwrap();
    let mut subscriber = TransitionSubscriber::open(&node, &cfg, DIMS).unwrap();
    for bad in [0, shm::MAX_BATCH + 1] {
        let err = TransitionPublisher::open(&node, &cfg, 2, bad, Shutdown::new())
            .err()
            .expect("refused");
        assert_eq!(
            err.to_string(),
            format!(
                "transport config: max_batch must be in 1..={}, got {bad}",
                shm::MAX_BATCH
            )
        );
    }
    let mut publisher = TransitionPublisher::open(&node, &cfg, 2, 3, Shutdown::new()).unwrap();
    // One thread: the subscriber's first poll attaches it (what the handshake proves).
    subscriber.poll(usize::MAX, |_| {}).unwrap();
    let mut got = Vec::new();
    assert_eq!(publisher.send_batch(&[]).unwrap(), None, "nothing to send");
    assert_eq!(publisher.counts(), (0, 0));
    // Two: one sample.
    let round: Vec<_> = (0..2).map(|k| message(2, k)).collect();
    assert_eq!(publisher.send_batch(&round).unwrap(), Some(1));
    assert_eq!(
        subscriber.poll(100, |m| got.push(*m)).unwrap(),
        shm::Polled {
            samples: 1,
            transitions: 2
        }
    );
    // Seven with a max_batch of 3: samples of 3, 3 and 1, in order; then a send alone.
    let round: Vec<_> = (2..9).map(|k| message(2, k)).collect();
    assert_eq!(publisher.send_batch(&round).unwrap(), Some(1));
    assert_eq!(publisher.send(&message(2, 9)).unwrap(), 1);
    assert_eq!(
        subscriber.poll(100, |m| got.push(*m)).unwrap(),
        shm::Polled {
            samples: 4,
            transitions: 8
        }
    );
    assert_eq!(got, (0..10).map(|k| message(2, k)).collect::<Vec<_>>());
    assert_eq!(publisher.counts(), (10, 0));
    // With nobody subscribed, every sample goes nowhere, and says so.
    drop(subscriber);
    let round: Vec<_> = (10..14).map(|k| message(2, k)).collect();
    assert_eq!(publisher.send_batch(&round).unwrap(), Some(0));
    assert_eq!(publisher.counts(), (14, 4));
}

#[test]
fn handshake_refuses_an_actor_with_other_dims() {
    watchdog(Duration::from_secs(60));
    let cfg = config("dims", 16);
    let stop = Shutdown::new();
    let learner = {
        let (cfg, stop) = (cfg.clone(), stop.clone());
        std::thread::spawn(move || {
            let node = shm::create_node("fairgne-test-learner-dims").unwrap();
            let wide = Dims::new(73, 219).unwrap();
            let mut subscriber = TransitionSubscriber::open(&node, &cfg, wide).unwrap();
            while !stop.is_requested() {
                subscriber.poll(16, |_| {}).unwrap();
                std::thread::sleep(Duration::from_millis(1));
            }
            subscriber.stats()
        })
    };
    let node = shm::create_node(&shm::actor_node_name(&cfg.prefix, 9)).unwrap();
    let publisher = TransitionPublisher::open(&node, &cfg, 9, 1, Shutdown::new()).unwrap();
    let err = publisher.handshake(DIMS, |_| {}).unwrap_err();
    stop.request();
    let stats = learner.join().unwrap();
    match err {
        ShmError::DimsRefused {
            actor_id,
            obs_dim,
            state_dim,
            learner_obs,
            learner_state,
        } => assert_eq!(
            (actor_id, obs_dim, state_dim, learner_obs, learner_state),
            (9, 58, 174, 73, 219)
        ),
        other => panic!("expected DimsRefused, got {other:?}"),
    }
    assert_eq!(
        (stats.handshakes_accepted, stats.handshakes_refused),
        (0, 1)
    );
}

#[test]
fn handshake_gives_up_on_stop_when_no_learner_answers() {
    let cfg = config("nolearner", 16);
    let node = shm::create_node(&shm::actor_node_name(&cfg.prefix, 4)).unwrap();
    let stop = Shutdown::new();
    let publisher = TransitionPublisher::open(&node, &cfg, 4, 1, stop.clone()).unwrap();
    let mut waits = 0;
    let err = publisher
        .handshake(DIMS, |tries| {
            waits = tries;
            if tries == 3 {
                stop.request();
            }
        })
        .unwrap_err();
    assert!(matches!(err, ShmError::Stopped), "{err:?}");
    assert_eq!(waits, 3);
}

#[test]
fn garbage_is_counted_and_never_delivered() {
    let cfg = config("garbage", 16);
    let node = shm::create_node("fairgne-test-garbage").unwrap();
    let mut subscriber = TransitionSubscriber::open(&node, &cfg, DIMS).unwrap();
    // A raw publisher on the same service, as a buggy or hostile process would open it.
    let service = node
        .service_builder(&ServiceName::new(&format!("{}/transitions", cfg.prefix)).unwrap())
        .publish_subscribe::<[Transition]>()
        .open()
        .unwrap();
    let raw = service
        .publisher_builder()
        .initial_max_slice_len(shm::MAX_BATCH + 1)
        .create()
        .unwrap();
    let mut bad_magic = message(1, 0);
    bad_magic.magic = 0x1234_5678;
    let mut nan = message(1, 1);
    nan.reward = f64::NAN;
    let mut wrong_dims = message(1, 2);
    wrong_dims.obs_dim = 73;
    // Bad messages inside a batch are dropped one by one; an empty sample carries nothing.
    let batches: [&[Transition]; 3] = [
        &[message(1, 0), bad_magic, nan],
        &[],
        &[message(1, 1), wrong_dims],
    ];
    for batch in batches {
        let sample = raw.loan_slice_uninit(batch.len()).unwrap();
        sample.write_from_slice(batch).send().unwrap();
    }
    let mut got = Vec::new();
    subscriber.poll(100, |m| got.push(*m)).unwrap();
    assert_eq!(got, vec![message(1, 0), message(1, 1)]);
    let stats = subscriber.stats();
    assert_eq!((stats.received, stats.valid, stats.invalid), (5, 2, 3));
    assert!(matches!(
        subscriber.last_invalid(),
        Some(WireError::DimsMismatch { obs_dim: 73, .. })
    ));
    // A longer batch than any publisher of ours sends is dropped whole, as one message.
    let long = vec![message(1, 2); shm::MAX_BATCH + 1];
    let sample = raw.loan_slice_uninit(long.len()).unwrap();
    sample.write_from_slice(&long).send().unwrap();
    let polled = subscriber.poll(100, |m| got.push(*m)).unwrap();
    assert_eq!((polled.samples, polled.transitions), (1, 0));
    assert_eq!(got.len(), 2, "nothing of it delivered");
    let stats = subscriber.stats();
    assert_eq!((stats.received, stats.valid, stats.invalid), (5, 2, 4));
    assert_eq!(
        subscriber.last_invalid(),
        Some(&WireError::BatchTooLong {
            len: shm::MAX_BATCH as u64 + 1,
            max: shm::MAX_BATCH
        })
    );
}

fn agent_layout(hidden: usize) -> AgentLayout {
    AgentLayout::new(
        AgentDims {
            obs_dim: 58,
            n_agents: 3,
            n_actions: 10,
            hidden,
            last_action: false,
        },
        0,
    )
}

fn weights(layout: &AgentLayout, scale: f32) -> Vec<f32> {
    (0..layout.len()).map(|i| i as f32 * scale).collect()
}

#[test]
fn policy_history_reaches_a_late_subscriber_and_bad_weights_are_refused() {
    let cfg = config("policy", 16);
    let node = shm::create_node("fairgne-test-policy").unwrap();
    let layout = agent_layout(4);
    let eps = (1.0, 0.05, 50_000);
    let header =
        |version, t_env| PolicyHeader::for_agent(&layout, version, t_env, eps, ACT_EPSILON_GREEDY);
    let publisher = PolicyPublisher::open(&node, &cfg, layout.len()).unwrap();
    publisher
        .publish(&header(1, 100), &weights(&layout, 1.0))
        .unwrap();
    publisher
        .publish(&header(2, 200), &weights(&layout, 2.0))
        .unwrap();

    // Created after both publications: history 1 gives it the newest only.
    let mut subscriber = PolicySubscriber::open(&node, &cfg, 58).unwrap();
    let mut params = Vec::new();
    assert_eq!(subscriber.try_latest(&mut params).unwrap(), None);
    publisher.update_connections().unwrap();
    let got = subscriber.try_latest(&mut params).unwrap().unwrap();
    assert_eq!((got.header.policy_version, got.header.t_env), (2, 200));
    assert_eq!(got.layout, layout);
    assert_eq!(params, weights(&layout, 2.0));
    assert_eq!(subscriber.try_latest(&mut params).unwrap(), None);

    // A header with a wrong layout hash, and NaN weights: refused, params untouched.
    let lying = PolicyHeader {
        layout_hash: header(3, 300).layout_hash ^ 1,
        ..header(3, 300)
    };
    publisher.publish(&lying, &weights(&layout, 3.0)).unwrap();
    assert_eq!(subscriber.try_latest(&mut params).unwrap(), None);
    let mut nan = weights(&layout, 4.0);
    nan[1] = f32::NAN;
    publisher.publish(&header(4, 400), &nan).unwrap();
    assert_eq!(subscriber.try_latest(&mut params).unwrap(), None);
    assert_eq!(params, weights(&layout, 2.0));
    assert_eq!(subscriber.invalid(), 2);
    assert!(matches!(
        subscriber.last_invalid(),
        Some(WireError::NonFinite {
            field: "params",
            index: 1
        })
    ));

    // A header that lies about its payload is refused before anything is sent.
    assert!(matches!(
        publisher.publish(&header(5, 0), &[0.0; 4]),
        Err(ShmError::Wire(WireError::ParamCount { .. }))
    ));

    // A bigger network than first sized for still goes out (power-of-two growth).
    let big = agent_layout(64);
    let mut wide = PolicySubscriber::open(&node, &cfg, 58).unwrap();
    publisher
        .publish(
            &PolicyHeader::for_agent(&big, 6, 600, eps, ACT_SAMPLE),
            &weights(&big, 1e-3),
        )
        .unwrap();
    let mut got = Vec::new();
    let received = wide.try_latest(&mut got).unwrap().unwrap();
    assert_eq!(received.header.policy_version, 6);
    assert_eq!(received.layout.dims.hidden, 64);
    assert_eq!(got, weights(&big, 1e-3));
}

#[test]
fn stop_ends_a_send_blocked_on_a_full_buffer() {
    watchdog(Duration::from_secs(60));
    let cfg = config("stop", 8);
    let learner_stop = Shutdown::new();
    let learner = {
        let (cfg, stop) = (cfg.clone(), learner_stop.clone());
        std::thread::spawn(move || {
            let node = shm::create_node("fairgne-test-learner-stop").unwrap();
            let mut subscriber = TransitionSubscriber::open(&node, &cfg, DIMS).unwrap();
            // Answers handshakes, takes no transitions.
            while !stop.is_requested() {
                subscriber.poll(0, |_| {}).unwrap();
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    let node = shm::create_node(&shm::actor_node_name(&cfg.prefix, 5)).unwrap();
    let stop = Shutdown::new();
    let mut publisher = TransitionPublisher::open(&node, &cfg, 5, 1, stop.clone()).unwrap();
    publisher.handshake(DIMS, |_| {}).unwrap();
    for k in 0..8 {
        assert_eq!(publisher.send(&message(5, k)).unwrap(), 1, "message {k}");
    }
    let stopper = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(200));
            stop.request();
        })
    };
    // The buffer holds 8: the ninth waits until the stop request.
    let err = publisher.send(&message(5, 8)).unwrap_err();
    assert!(matches!(err, ShmError::Stopped), "{err:?}");
    stopper.join().unwrap();
    learner_stop.request();
    learner.join().unwrap();
}

#[test]
fn a_killed_learner_is_cleaned_up_and_the_blocked_actor_resumes() {
    watchdog(Duration::from_secs(120));
    let cfg = config("killed", 8);
    let mut child = spawn_child("stalled-learner", &cfg, &[]);
    read_line_starting(&mut child, "ready");

    let stop = Shutdown::new();
    let dead_seen = Arc::new(Mutex::new(Vec::<String>::new()));
    let cleaner = {
        let dead_seen = dead_seen.clone();
        shm::spawn_cleaner(cfg.cleanup_interval(), stop.clone(), move |dead| {
            dead_seen.lock().unwrap().extend(dead.names)
        })
        .unwrap()
    };
    let node = shm::create_node(&shm::actor_node_name(&cfg.prefix, 6)).unwrap();
    let mut publisher = TransitionPublisher::open(&node, &cfg, 6, 1, stop.clone()).unwrap();
    publisher.handshake(DIMS, |_| {}).unwrap();
    for k in 0..8 {
        assert_eq!(publisher.send(&message(6, k)).unwrap(), 1);
    }
    let child = Arc::new(Mutex::new(child));
    let killer = {
        let child = child.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            let mut child = child.lock().unwrap();
            child.kill().unwrap(); // SIGKILL
            child.wait().unwrap();
        })
    };
    // Blocks on the stalled learner's full buffer until it is killed and cleaned up; then
    // nobody is connected.
    assert_eq!(publisher.send(&message(6, 8)).unwrap(), 0);
    assert_eq!(publisher.send(&message(6, 9)).unwrap(), 0);
    killer.join().unwrap();
    // The send gives up once the dead learner's port is gone; removing its node from the
    // listing can lag that by a cleanup interval on a loaded machine: give the cleaner a
    // few seconds before looking (it runs every 50 ms).
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while std::time::Instant::now() < deadline
        && shm::list_nodes()
            .iter()
            .any(|n| n.name == "fairgne-test-stalled-learner")
    {
        std::thread::sleep(Duration::from_millis(50));
    }
    stop.request();
    cleaner.join().unwrap();
    assert_eq!(publisher.counts(), (10, 2));
    // Cleaned up — by our cleaner, or by any other process creating a node meanwhile
    // (iceoryx2 cleans on node creation), so which one saw it is not asserted.
    let dead = dead_seen.lock().unwrap().clone();
    let left = shm::list_nodes();
    assert!(
        !left
            .iter()
            .any(|n| n.name == "fairgne-test-stalled-learner"),
        "still listed: {left:?} (our cleaner saw {dead:?})"
    );
    assert!(
        left.iter()
            .any(|n| n.alive && n.name == shm::actor_node_name(&cfg.prefix, 6)),
        "{left:?}"
    );

    // A new learner connects, and after a handshake the stream is lossless again.
    let learner_stop = Shutdown::new();
    let received = Arc::new(Mutex::new(HashMap::<u64, Transition>::new()));
    let learner = {
        let (cfg, stop, received) = (cfg.clone(), learner_stop.clone(), received.clone());
        std::thread::spawn(move || {
            let node = shm::create_node("fairgne-test-learner-2").unwrap();
            let mut subscriber = TransitionSubscriber::open(&node, &cfg, DIMS).unwrap();
            while !stop.is_requested() {
                subscriber
                    .poll(64, |m| {
                        received
                            .lock()
                            .unwrap()
                            .insert(m.episode_id * 100 + u64::from(m.t), *m);
                    })
                    .unwrap();
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    let mut publisher = TransitionPublisher::open(&node, &cfg, 6, 1, Shutdown::new()).unwrap();
    publisher.handshake(DIMS, |_| {}).unwrap();
    for k in 100..200 {
        assert_eq!(publisher.send(&message(6, k)).unwrap(), 1);
    }
    let deadline = Instant::now() + Duration::from_secs(30);
    while received.lock().unwrap().len() < 100 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    learner_stop.request();
    learner.join().unwrap();
    assert_eq!(received.lock().unwrap().len(), 100);
}
