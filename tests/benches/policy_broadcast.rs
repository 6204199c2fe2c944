//! Policy-broadcast latency over iceoryx2: the learner's `PolicyPublisher::publish` of the
//! agent network (the size the default config has) to an actor's `PolicySubscriber`
//! polling the way the actor does (every 1 ms while waiting, once per episode start when
//! acting). Publisher and subscriber are separate iceoryx2 nodes on separate threads.
//! `cargo bench -p fairgne-tests --bench policy_broadcast`

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fairgne_core::qnet::{AgentDims, AgentLayout};
use fairgne_transport::shm::{PolicyPublisher, PolicySubscriber, ShmConfig, create_node};
use fairgne_transport::wire::{ACT_EPSILON_GREEDY, PolicyHeader};

fn percentile(xs: &mut [f64], p: f64) -> f64 {
    xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    xs[((xs.len() - 1) as f64 * p).round() as usize]
}

fn run(hidden: usize, n: u64, gap: Duration, poll: Duration) -> (Vec<f64>, u64) {
    let layout = AgentLayout::new(
        AgentDims {
            obs_dim: 73,
            n_agents: 3,
            n_actions: 10,
            hidden,
            last_action: false,
        },
        0,
    );
    let cfg = ShmConfig {
        prefix: format!(
            "fgbench-policy-{}-{hidden}-{}",
            std::process::id(),
            poll.as_micros()
        ),
        ..ShmConfig::default()
    };
    let sent: Arc<Mutex<Vec<Instant>>> = Arc::new(Mutex::new(Vec::new()));
    let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let sub = {
        let (cfg, sent, done) = (cfg.clone(), sent.clone(), done.clone());
        std::thread::spawn(move || {
            let node = create_node("fgbench-actor").unwrap();
            let mut s = PolicySubscriber::open(&node, &cfg, 73).unwrap();
            ready_tx.send(()).unwrap();
            let mut params = Vec::new();
            let mut lat = Vec::new();
            let mut seen = 0u64;
            while !done.load(std::sync::atomic::Ordering::SeqCst) {
                if let Some(p) = s.try_latest(&mut params).unwrap() {
                    let now = Instant::now();
                    let v = p.header.policy_version;
                    if v < seen {
                        eprintln!("regression: got {v} after {seen}");
                    }
                    if v > seen {
                        seen = v;
                        let t = sent.lock().unwrap()[(v - 1) as usize];
                        lat.push(now.duration_since(t).as_secs_f64() * 1e6);
                    }
                }
                std::thread::sleep(poll);
            }
            (lat, seen)
        })
    };
    ready_rx.recv().unwrap();
    let node = create_node("fgbench-learner").unwrap();
    let publisher = PolicyPublisher::open(&node, &cfg, layout.len()).unwrap();
    let params: Vec<f32> = (0..layout.len()).map(|i| i as f32 * 1e-4).collect();
    for v in 1..=n {
        publisher.update_connections().unwrap();
        let h =
            PolicyHeader::for_agent(&layout, v, v * 50, (1.0, 0.05, 50_000), ACT_EPSILON_GREEDY);
        sent.lock().unwrap().push(Instant::now());
        publisher.publish(&h, &params).unwrap();
        std::thread::sleep(gap);
    }
    std::thread::sleep(Duration::from_millis(50));
    done.store(true, std::sync::atomic::Ordering::SeqCst);
    let (lat, _seen) = sub.join().unwrap();
    (lat, layout.len() as u64)
}

fn main() {
    for (hidden, poll_us) in [(64usize, 1000u64), (64, 50), (64, 50_000)] {
        let n = 400;
        let (mut lat, params) = run(
            hidden,
            n,
            Duration::from_millis(5),
            Duration::from_micros(poll_us),
        );
        let got = lat.len();
        println!(
            "policy broadcast: {params} params ({} KiB), publish every 5 ms, actor polls every {poll_us} µs: \
             {got}/{n} versions seen, latency p50 {:.0} µs, p99 {:.0} µs",
            params * 4 / 1024,
            percentile(&mut lat, 0.5),
            percentile(&mut lat, 0.99)
        );
    }
}
