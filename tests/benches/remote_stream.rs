//! A remote actor's transition stream, measured through the real code on loopback: the
//! learner's gRPC server (`transport::grpc::serve`, validation included) fed by the actor's
//! `TransitionSender`, at 1, 8 and 16 transitions per message, plaintext and with mutual TLS
//! (certificates made here with rcgen); against shared memory (`TransitionPublisher` →
//! `TransitionSubscriber`, validation included) in the same run, with the same batching.
//! Transitions per second, median of `FAIRGNE_BENCH_REPS` (3) runs of
//! `FAIRGNE_BENCH_N` (200 000) transitions, the first tenth of each a warm-up.
//!
//! `cargo bench -p fairgne-tests --bench remote_stream`

use std::sync::Arc;
use std::time::{Duration, Instant};

use fairgne_core::shutdown::Shutdown;
use fairgne_hospital::{N_ACTIONS, N_AGENTS};
use fairgne_transport::grpc::{
    self, ClientTls, Remote, ServerSecurity, ServerTls, TransitionSender,
};
use fairgne_transport::shm::{self, ShmConfig, TransitionPublisher, TransitionSubscriber};
use fairgne_transport::wire::{Dims, Transition, flags};
use rcgen::{
    BasicConstraints, CertificateParams, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, SanType,
};

const DIMS: Dims = Dims {
    obs_dim: 73,
    state_dim: 219,
};

fn env_usize(k: &str, default: usize) -> usize {
    std::env::var(k)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Valid step messages of actor 7 (t ≥ 1: no episode starts, the receivers only validate).
fn messages(n: usize) -> Vec<Transition> {
    (0..n)
        .map(|i| {
            let mut m = Transition::new(7, 1, 1 + (i % 40) as u32, DIMS);
            for a in 0..N_AGENTS {
                let mut avail = [false; N_ACTIONS];
                avail[0] = true;
                avail[1 + a] = true;
                m.set_avail(a, &avail);
                m.obs_mut(a).fill(0.25 * a as f32);
            }
            m.actions = [1, 2, 0];
            m.jfi = 0.5;
            m.set_flag(flags::ACTIVE, true);
            m.state_mut().fill(0.5);
            m
        })
        .collect()
}

struct Certs {
    server: ServerTls,
    client: ClientTls,
}

fn certs() -> Certs {
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca_key = KeyPair::generate().unwrap();
    let ca_pem = ca.self_signed(&ca_key).unwrap().pem();
    let issuer = Issuer::new(ca, ca_key);
    let leaf = |purpose| {
        let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
        p.subject_alt_names = vec![SanType::IpAddress("127.0.0.1".parse().unwrap())];
        p.extended_key_usages = vec![purpose];
        let key = KeyPair::generate().unwrap();
        let cert = p.signed_by(&key, &issuer).unwrap();
        (cert.pem().into_bytes(), key.serialize_pem().into_bytes())
    };
    let (sc, sk) = leaf(ExtendedKeyUsagePurpose::ServerAuth);
    let client = leaf(ExtendedKeyUsagePurpose::ClientAuth);
    Certs {
        server: ServerTls {
            cert_pem: sc,
            key_pem: sk,
            client_ca_pem: Some(ca_pem.clone().into_bytes()),
        },
        client: ClientTls {
            ca_pem: ca_pem.into_bytes(),
            identity: Some(client),
            domain: None,
        },
    }
}

/// Transitions per second through the learner's gRPC server, `k` per message.
fn grpc_rate(msgs: &[Transition], k: usize, tls: Option<&Certs>) -> f64 {
    let stop = Shutdown::new();
    let security = ServerSecurity {
        tls: tls.map(|c| c.server.clone()),
        token: None,
    };
    let mut intake = grpc::serve(
        "127.0.0.1:0".parse().unwrap(),
        DIMS,
        security,
        Default::default(),
        stop.clone(),
    )
    .unwrap();
    let url = intake.bound.to_string();
    let n = msgs.len();
    let warm = n / 10;
    let drain = std::thread::spawn(move || {
        let (mut got, mut t0) = (0usize, None);
        while got < n {
            match intake.events.blocking_recv() {
                Some(grpc::RemoteEvent::Transitions { msgs, .. }) => {
                    got += msgs.len();
                    if t0.is_none() && got >= warm {
                        t0 = Some((Instant::now(), got));
                    }
                }
                Some(_) => {}
                None => break,
            }
        }
        let (t0, at) = t0.unwrap();
        (got - at) as f64 / t0.elapsed().as_secs_f64()
    });
    let rt = grpc::client_runtime().unwrap();
    let remote = Remote::new(&url, tls.map(|c| c.client.clone()), None).unwrap();
    let mut sender = TransitionSender::new(rt, remote, 7, 1, stop.clone());
    sender.handshake(|_, _| {}).unwrap();
    for chunk in msgs.chunks(k) {
        assert_eq!(sender.send_batch(chunk).unwrap(), Some(1));
    }
    let rate = drain.join().unwrap();
    drop(sender);
    stop.request();
    rate
}

/// The same through iceoryx2 shared memory (publisher and subscriber threads of this process).
fn shm_rate(msgs: &Arc<Vec<Transition>>, k: usize, rep: usize) -> f64 {
    let cfg = ShmConfig {
        prefix: format!("fairgne-bench-remote-{}-{k}-{rep}", std::process::id()),
        hello_retry_ms: 20,
        ..ShmConfig::default()
    };
    let stop = Shutdown::new();
    let n = msgs.len();
    let warm = n / 10;
    let (c2, s2) = (cfg.clone(), stop.clone());
    let receiver = std::thread::spawn(move || {
        let node = shm::create_node(&format!(
            "fairgne-bench-learner-{}-{k}-{rep}",
            std::process::id()
        ))
        .unwrap();
        let mut sub = TransitionSubscriber::open(&node, &c2, DIMS).unwrap();
        let (mut got, mut t0) = (0usize, None);
        while got < n && !s2.is_requested() {
            let p = sub.poll(1024, |_| {}).unwrap();
            if p.samples == 0 {
                std::hint::spin_loop();
                continue;
            }
            got = sub.stats().valid as usize;
            if t0.is_none() && got >= warm {
                t0 = Some((Instant::now(), got));
            }
        }
        let (t0, at) = t0.unwrap();
        (got - at) as f64 / t0.elapsed().as_secs_f64()
    });
    let node = shm::create_node(&format!(
        "fairgne-bench-actor-{}-{k}-{rep}",
        std::process::id()
    ))
    .unwrap();
    let mut publisher = TransitionPublisher::open(&node, &cfg, 7, k, stop.clone()).unwrap();
    publisher.handshake(DIMS, |_| {}).unwrap();
    for chunk in msgs.chunks(k) {
        publisher.send_batch(chunk).unwrap();
    }
    let rate = receiver.join().unwrap();
    stop.request();
    rate
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn main() {
    let n = env_usize("FAIRGNE_BENCH_N", 200_000);
    let reps = env_usize("FAIRGNE_BENCH_REPS", 3);
    let msgs = Arc::new(messages(n));
    let certs = certs();
    println!(
        "{n} transitions of {} bytes per run, median of {reps} runs",
        size_of::<Transition>()
    );
    for k in [1usize, 8, 16] {
        let mut shm_r = Vec::new();
        let (mut plain, mut tls) = (Vec::new(), Vec::new());
        for rep in 0..reps {
            shm_r.push(shm_rate(&msgs, k, rep));
            plain.push(grpc_rate(&msgs, k, None));
            tls.push(grpc_rate(&msgs, k, Some(&certs)));
            std::thread::sleep(Duration::from_millis(100));
        }
        let (s, p, t) = (median(shm_r), median(plain), median(tls));
        println!(
            "{k:>2} per message: shared memory {:>9.0}/s | gRPC {:>8.0}/s ({:.1}x slower) | gRPC + mutual TLS {:>8.0}/s ({:.2}x the plaintext stream)",
            s,
            p,
            s / p,
            t,
            t / p
        );
    }
}
