//! The learner's network transport with TLS, client certificates and a bearer token: the real
//! `fairgne-learner` and `fairgne-actor` binaries with certificates made here (rcgen). A
//! remote actor with the right CA, its own certificate and the token trains; a client that
//! trusts another CA, has no client certificate, no token or speaks plaintext is refused.

use std::path::Path;
use std::time::Duration;

use fairgne_proto::v1::GetStatsRequest;
use fairgne_proto::v1::WatchPolicyRequest;
use fairgne_proto::v1::dual_coordinator_client::DualCoordinatorClient;
use fairgne_proto::v1::learner_stream_client::LearnerStreamClient;
use fairgne_tests::{
    ACTOR_BIN, CoordinatorProcess, LEARNER_BIN, Spawned, TempDir, actor_args, learner_args,
    read_jsonl, tiny_config, unique_prefix, wait_until,
};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    SanType,
};
use tonic::transport::{Certificate, ClientTlsConfig, Identity};

struct Ca {
    pem: String,
    issuer: Issuer<'static, KeyPair>,
}

fn ca(name: &str) -> Ca {
    let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.distinguished_name.push(DnType::CommonName, name);
    let key = KeyPair::generate().unwrap();
    let pem = p.self_signed(&key).unwrap().pem();
    Ca {
        pem,
        issuer: Issuer::new(p, key),
    }
}

/// A leaf certificate signed by `ca`: (certificate PEM, key PEM).
fn leaf(ca: &Ca, name: &str, purpose: ExtendedKeyUsagePurpose) -> (String, String) {
    let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
    p.distinguished_name.push(DnType::CommonName, name);
    p.subject_alt_names = vec![
        SanType::DnsName("localhost".try_into().unwrap()),
        SanType::IpAddress("127.0.0.1".parse().unwrap()),
    ];
    p.extended_key_usages = vec![purpose];
    let key = KeyPair::generate().unwrap();
    let cert = p.signed_by(&key, &ca.issuer).unwrap();
    (cert.pem(), key.serialize_pem())
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

/// A channel to `addr` with `tls` (or plaintext); `None` when the connection (the TLS
/// handshake included) fails.
async fn connect(addr: &str, tls: Option<ClientTlsConfig>) -> Option<tonic::transport::Channel> {
    fairgne_tests::grpc_channel(addr, tls).await
}

/// `WatchPolicy` with `tls` (or plaintext) and `token`: the code of its status, or OK.
fn try_watch(addr: &str, tls: Option<ClientTlsConfig>, token: Option<&str>) -> tonic::Code {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let Some(channel) = connect(addr, tls).await else {
            return tonic::Code::Unavailable;
        };
        let mut req = tonic::Request::new(WatchPolicyRequest {});
        if let Some(t) = token {
            req.metadata_mut()
                .insert("authorization", format!("Bearer {t}").parse().unwrap());
        }
        match LearnerStreamClient::new(channel).watch_policy(req).await {
            Ok(s) => match s.into_inner().message().await {
                Ok(Some(_)) => tonic::Code::Ok,
                Ok(None) => tonic::Code::Aborted,
                Err(e) => e.code(),
            },
            Err(e) => e.code(),
        }
    })
}

#[test]
fn mutual_tls_and_the_token_admit_the_right_actor_and_refuse_the_rest() {
    let dir = TempDir::new("tls").unwrap();
    let d = dir.path();
    let (good, other) = (ca("fairgne test CA"), ca("someone else's CA"));
    let (server_cert, server_key) = leaf(&good, "learner", ExtendedKeyUsagePurpose::ServerAuth);
    let (client_cert, client_key) = leaf(&good, "actor", ExtendedKeyUsagePurpose::ClientAuth);
    let (rogue_cert, rogue_key) = leaf(&other, "rogue", ExtendedKeyUsagePurpose::ClientAuth);
    let ca_file = write(d, "ca.pem", &good.pem);
    let cert_file = write(d, "learner.pem", &server_cert);
    let key_file = write(d, "learner.key", &server_key);
    let client_cert_file = write(d, "actor.pem", &client_cert);
    let client_key_file = write(d, "actor.key", &client_key);
    let token_file = write(d, "token", "s3cret-token\n");

    let config = d.join("train.toml");
    let text = unshaped(&tiny_config(0.85, 1_000_000, 3));
    std::fs::write(&config, text).unwrap();
    let prefix = unique_prefix("tls");
    let run = d.join("run");
    let extra = [
        "--grpc-addr",
        "127.0.0.1:0",
        "--grpc-tls-cert",
        &cert_file,
        "--grpc-tls-key",
        &key_file,
        "--grpc-tls-client-ca",
        &ca_file,
        "--grpc-auth-token-file",
        &token_file,
    ];
    // No coordinator: shaping "none" takes no λ.
    let args = learner_args(&config, &run, "http://127.0.0.1:9", &prefix, &extra);
    let mut learner = Spawned::spawn(LEARNER_BIN, &args).unwrap();
    let addr = learner
        .wait_for_line("grpc on ", Duration::from_secs(30))
        .unwrap();
    learner
        .wait_for_line("ready", Duration::from_secs(30))
        .unwrap();

    let trusted = || ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&good.pem));
    let me = Identity::from_pem(&client_cert, &client_key);
    let token = Some("s3cret-token");
    // The right CA, a client certificate and the token: the current weights come.
    assert_eq!(
        try_watch(&addr, Some(trusted().identity(me.clone())), token),
        tonic::Code::Ok
    );
    // No token, or the wrong one.
    assert_eq!(
        try_watch(&addr, Some(trusted().identity(me.clone())), None),
        tonic::Code::Unauthenticated
    );
    assert_eq!(
        try_watch(&addr, Some(trusted().identity(me.clone())), Some("guess")),
        tonic::Code::Unauthenticated
    );
    // A client that trusts another CA does not accept the learner's certificate; one with
    // no client certificate, or one from another CA, is refused by the learner; plaintext
    // gets no further than the handshake.
    let wrong_ca = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(&other.pem))
        .identity(me);
    assert_ne!(try_watch(&addr, Some(wrong_ca), token), tonic::Code::Ok);
    assert_ne!(try_watch(&addr, Some(trusted()), token), tonic::Code::Ok);
    let rogue = trusted().identity(Identity::from_pem(&rogue_cert, &rogue_key));
    assert_ne!(try_watch(&addr, Some(rogue), token), tonic::Code::Ok);
    assert_ne!(try_watch(&addr, None, token), tonic::Code::Ok);

    // The real actor over TLS with its certificate and the token is trained on.
    let tls_flags = [
        "--transport",
        "grpc",
        "--learner",
        &addr,
        "--tls-ca",
        &ca_file,
        "--tls-cert",
        &client_cert_file,
        "--tls-key",
        &client_key_file,
        "--tls-domain",
        "localhost",
        "--auth-token-file",
        &token_file,
    ];
    let mut a = actor_args(&config, 31, "http://127.0.0.1:9", &prefix, &tls_flags);
    // No coordinator for the actor either.
    let at = a.iter().position(|x| x == "--coordinator").unwrap();
    a.drain(at..at + 2);
    let mut actor = Spawned::spawn(ACTOR_BIN, &a).unwrap();
    let episodes = run.join("episodes.jsonl");
    wait_until(
        Duration::from_secs(60),
        "episodes of the TLS actor trained",
        || {
            read_jsonl(&episodes)
                .iter()
                .filter(|e| e["outcome"] == "trained" && e["actor"] == 31)
                .count()
                >= 3
        },
    )
    .unwrap_or_else(|e| {
        panic!(
            "{e}\nactor:\n{}\nlearner:\n{}",
            actor.stderr(),
            learner.stderr()
        )
    });
    actor.terminate().unwrap();
    assert!(actor.wait_exit(Duration::from_secs(20)).unwrap().success());
    learner.terminate().unwrap();
    assert!(
        learner
            .wait_exit(Duration::from_secs(20))
            .unwrap()
            .success()
    );
}

/// `GetStats` from the coordinator at `addr` with `tls` (or plaintext): episodes accepted,
/// or the code of the failure.
fn coordinator_stats(addr: &str, tls: Option<ClientTlsConfig>) -> Result<u64, tonic::Code> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let channel = connect(addr, tls).await.ok_or(tonic::Code::Unavailable)?;
        DualCoordinatorClient::new(channel)
            .get_stats(GetStatsRequest::default())
            .await
            .map(|r| r.into_inner().episodes_accepted)
            .map_err(|e| e.code())
    })
}

/// The coordinator with mutual TLS: the right client is served, a client trusting another
/// CA, without a certificate or in plaintext is not; a real actor with
/// `--coordinator-tls-*` reports its episodes. And plaintext on a non-loopback address is
/// refused without `--insecure`.
#[test]
fn the_coordinator_serves_mutual_tls_and_refuses_plaintext_beyond_loopback() {
    let dir = TempDir::new("coord-tls").unwrap();
    let d = dir.path();
    let (good, other) = (ca("fairgne test CA"), ca("someone else's CA"));
    let (server_cert, server_key) = leaf(&good, "coordinator", ExtendedKeyUsagePurpose::ServerAuth);
    let (client_cert, client_key) = leaf(&good, "actor", ExtendedKeyUsagePurpose::ClientAuth);
    let ca_file = write(d, "ca.pem", &good.pem);
    let cert_file = write(d, "coord.pem", &server_cert);
    let key_file = write(d, "coord.key", &server_key);
    let client_cert_file = write(d, "actor.pem", &client_cert);
    let client_key_file = write(d, "actor.key", &client_key);

    // Plaintext beyond loopback needs --insecure.
    let out = std::process::Command::new(
        fairgne_tests::bin_path(fairgne_tests::COORDINATOR_BIN).unwrap(),
    )
    .args(["--listen", "0.0.0.0:0"])
    .output()
    .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("not a loopback address") && err.contains("--insecure"),
        "{err}"
    );

    let coord = CoordinatorProcess::start(&[
        "--tls-cert",
        &cert_file,
        "--tls-key",
        &key_file,
        "--tls-client-ca",
        &ca_file,
        "--update-every",
        "1",
    ])
    .unwrap();
    let addr = coord.addr.to_string();
    let trusted = || ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&good.pem));
    let me = Identity::from_pem(&client_cert, &client_key);
    assert_eq!(
        coordinator_stats(&addr, Some(trusted().identity(me.clone()))),
        Ok(0)
    );
    assert!(
        coordinator_stats(&addr, Some(trusted())).is_err(),
        "no client certificate"
    );
    let wrong = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(&other.pem))
        .identity(me.clone());
    assert!(coordinator_stats(&addr, Some(wrong)).is_err(), "another CA");
    assert!(coordinator_stats(&addr, None).is_err(), "plaintext");

    // A real actor reports to it over mutual TLS (no learner: it waits for weights, so run
    // a learner without shaping too).
    let config = d.join("train.toml");
    let text = unshaped(&tiny_config(0.85, 1_000_000, 3));
    std::fs::write(&config, text).unwrap();
    let prefix = unique_prefix("coord-tls");
    let run = d.join("run");
    let mut learner = Spawned::spawn(
        LEARNER_BIN,
        &learner_args(&config, &run, "http://127.0.0.1:9", &prefix, &[]),
    )
    .unwrap();
    learner
        .wait_for_line("ready", Duration::from_secs(30))
        .unwrap();
    let url = format!("https://{}", coord.addr);
    let flags = [
        "--coordinator-tls-ca",
        &ca_file,
        "--coordinator-tls-cert",
        &client_cert_file,
        "--coordinator-tls-key",
        &client_key_file,
    ];
    let mut actor =
        Spawned::spawn(ACTOR_BIN, &actor_args(&config, 41, &url, &prefix, &flags)).unwrap();
    let me2 = me.clone();
    wait_until(
        Duration::from_secs(60),
        "episodes reported over TLS",
        || coordinator_stats(&addr, Some(trusted().identity(me2.clone()))).is_ok_and(|n| n >= 3),
    )
    .unwrap_or_else(|e| panic!("{e}\nactor:\n{}", actor.stderr()));
    actor.terminate().unwrap();
    assert!(actor.wait_exit(Duration::from_secs(20)).unwrap().success());
    learner.terminate().unwrap();
    assert!(
        learner
            .wait_exit(Duration::from_secs(20))
            .unwrap()
            .success()
    );
}

/// `tiny_config` without shaping: no multiplier, so no `[dual]` key but τ (which a config
/// without one refuses).
fn unshaped(tiny: &str) -> String {
    tiny.replace("mode = \"fair_gne\"", "mode = \"none\"")
        .replace("eta = 0.05\nupdate_every = 2\n", "")
}
