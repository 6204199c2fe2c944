//! The one client of the dual coordinator, shared by the actor and the learner: finding and
//! dialling it ([`Endpoint`]), following `WatchLambda` ([`watch_lambda`], one validation
//! rule: [`Lambda::from_update`]), and reporting episode summaries ([`ReportClient`]: the
//! conversion, the bearer token, incarnations, and what each refusal means).

use std::path::PathBuf;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use fairgne_core::backoff::Backoff;
use fairgne_core::dual::EpisodeSummary;
use fairgne_core::shutdown::Shutdown;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::transport::{Channel, ClientTlsConfig, Endpoint as TonicEndpoint};

/// The TLS every coordinator connection of this process uses, once set.
static COORDINATOR_TLS: std::sync::OnceLock<ClientTlsConfig> = std::sync::OnceLock::new();

/// Makes every coordinator connection of this process use `tls` (a process talks to one
/// coordinator); an address without a scheme then means `https://`. Call it once, at start;
/// false if it was set already.
pub fn use_coordinator_tls(tls: ClientTlsConfig) -> bool {
    COORDINATOR_TLS.set(tls).is_ok()
}

use crate::v1 as pb;
use crate::v1::dual_coordinator_client::DualCoordinatorClient;

/// Where the coordinator is.
#[derive(Debug, Clone)]
pub enum Endpoint {
    /// `http://host:port` or `host:port`.
    Url(String),
    /// A file holding `host:port`, read again at every connection attempt, so a coordinator
    /// restarted on another port (port 0) is found again.
    AddrFile(PathBuf),
}

/// The coordinator's address as every process that dials it takes it: `--coordinator` or
/// `--coordinator-addr-file`. Each binary names the flags' environment variables
/// ([`CoordinatorArgs::with_env`]), so they stay its own (`FAIRGNE_ACTOR_…`,
/// `FAIRGNE_LEARNER_…`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct CoordinatorArgs {
    /// The dual coordinator's gRPC address (`http://host:port` or `host:port`).
    #[arg(long, conflicts_with = "coordinator_addr_file")]
    pub coordinator: Option<String>,
    /// A file holding the coordinator's `host:port`, read again at every reconnection (a
    /// coordinator restarted on another port is found again).
    #[arg(long)]
    pub coordinator_addr_file: Option<PathBuf>,
}

impl CoordinatorArgs {
    /// `cmd` (a binary's command with these flags flattened in) with the flags reading the
    /// environment variables `url` and `file`.
    pub fn with_env(cmd: clap::Command, url: &'static str, file: &'static str) -> clap::Command {
        cmd.mut_arg("coordinator", |a| a.env(url))
            .mut_arg("coordinator_addr_file", |a| a.env(file))
    }

    /// The endpoint the flags name, if any.
    pub fn endpoint(&self) -> Option<Endpoint> {
        match (&self.coordinator, &self.coordinator_addr_file) {
            (Some(url), _) => Some(Endpoint::Url(url.clone())),
            (None, Some(file)) => Some(Endpoint::AddrFile(file.clone())),
            (None, None) => None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EndpointError {
    // `error`, not `source`: the message holds it (a source too would print it twice).
    #[error("reading the coordinator address from {path}: {error}")]
    AddrFile {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("empty coordinator address")]
    Empty,
    #[error("coordinator address {url:?}: {source}")]
    Invalid {
        url: String,
        source: tonic::transport::Error,
    },
    #[error("connecting to the coordinator at {url}: {source}")]
    Connect {
        url: String,
        source: tonic::transport::Error,
    },
}

impl Endpoint {
    /// The URL to dial now (an address file is read at each call).
    pub fn url(&self) -> Result<String, EndpointError> {
        let raw = match self {
            Endpoint::Url(u) => u.trim().to_string(),
            Endpoint::AddrFile(p) => std::fs::read_to_string(p)
                .map_err(|error| EndpointError::AddrFile {
                    path: p.clone(),
                    error,
                })?
                .trim()
                .to_string(),
        };
        if raw.is_empty() {
            return Err(EndpointError::Empty);
        }
        let scheme = if COORDINATOR_TLS.get().is_some() {
            "https"
        } else {
            "http"
        };
        Ok(if raw.contains("://") {
            raw
        } else {
            format!("{scheme}://{raw}")
        })
    }

    /// Connects (2 s connect timeout). `request_timeout` bounds each unary call; leave it
    /// `None` for a client that holds a `WatchLambda` stream open.
    pub async fn connect(
        &self,
        request_timeout: Option<Duration>,
    ) -> Result<DualCoordinatorClient<Channel>, EndpointError> {
        let url = self.url()?;
        let mut endpoint =
            TonicEndpoint::from_shared(url.clone()).map_err(|source| EndpointError::Invalid {
                url: url.clone(),
                source,
            })?;
        endpoint = endpoint
            .connect_timeout(Duration::from_secs(2))
            .tcp_nodelay(true);
        if let Some(tls) = COORDINATOR_TLS.get() {
            endpoint =
                endpoint
                    .tls_config(tls.clone())
                    .map_err(|source| EndpointError::Invalid {
                        url: url.clone(),
                        source,
                    })?;
        }
        if let Some(t) = request_timeout {
            endpoint = endpoint.timeout(t);
        }
        let channel = endpoint
            .connect()
            .await
            .map_err(|source| EndpointError::Connect { url, source })?;
        Ok(DualCoordinatorClient::new(channel))
    }
}

/// A random, nonzero 64-bit incarnation for a process that reports episodes: the
/// coordinator deduplicates per (actor id, incarnation), so a restarted actor never collides
/// with its previous run. Seeded by the standard library's per-process OS randomness, mixed
/// with the time and the pid.
pub fn new_incarnation() -> u64 {
    use std::hash::{BuildHasher as _, Hasher as _};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or_default();
    h.write_u128(now);
    h.write_u32(std::process::id());
    h.finish().max(1)
}

/// The coordinator's multiplier as a client may use it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lambda {
    pub lambda: f64,
    pub version: u64,
    pub tau: f64,
    /// The γ episode summaries must be discounted with.
    pub gamma: f64,
    pub updates: u64,
}

impl Lambda {
    /// The one rule for a `LambdaUpdate` a client acts on: λ finite and ≥ 0, τ and γ in
    /// (0, 1]. Anything else is ignored (and logged) by [`watch_lambda`].
    pub fn from_update(u: &pb::LambdaUpdate) -> Result<Self, String> {
        let unit = |x: f64| x > 0.0 && x <= 1.0;
        if !(u.lambda.is_finite() && u.lambda >= 0.0) {
            return Err(format!("λ = {} is not a finite number ≥ 0", u.lambda));
        }
        if !unit(u.tau) || !unit(u.gamma) {
            return Err(format!(
                "τ = {} and γ = {} must be in (0, 1]",
                u.tau, u.gamma
            ));
        }
        Ok(Self {
            lambda: u.lambda,
            version: u.version,
            tau: u.tau,
            gamma: u.gamma,
            updates: u.updates,
        })
    }
}

/// What [`watch_lambda`] tells its caller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Watched {
    /// A valid value (the first after a (re)connection included).
    Value(Lambda),
    /// The stream broke or could not be opened; it is retried with backoff.
    Lost,
}

/// The jittered backoff every coordinator client uses: 100 ms doubling to 5 s.
pub fn backoff(seed: u64) -> Backoff {
    Backoff::new(Duration::from_millis(100), Duration::from_secs(5), seed)
}

/// Follows `WatchLambda` until `stop`, reconnecting with [`backoff`]; every valid value and
/// every loss goes to `on`.
pub async fn watch_lambda(
    endpoint: Endpoint,
    stop: Shutdown,
    seed: u64,
    mut on: impl FnMut(Watched),
) {
    let mut backoff = backoff(seed);
    while !stop.is_requested() {
        let lost = tokio::select! {
            r = watch_once(&endpoint, &mut backoff, &mut on) => r,
            () = stop.requested() => return,
        };
        on(Watched::Lost);
        let wait = backoff.next_delay();
        tracing::warn!(error = %lost, retry_in_ms = wait.as_millis() as u64, "λ stream lost");
        tokio::select! {
            () = tokio::time::sleep(wait) => {}
            () = stop.requested() => return,
        }
    }
}

/// One connection's stream; returns why it ended.
async fn watch_once(
    endpoint: &Endpoint,
    backoff: &mut Backoff,
    on: &mut impl FnMut(Watched),
) -> String {
    let mut client = match endpoint.connect(None).await {
        Ok(c) => c,
        Err(e) => return e.to_string(),
    };
    let mut stream = match client.watch_lambda(pb::WatchLambdaRequest {}).await {
        Ok(r) => r.into_inner(),
        Err(s) => return format!("WatchLambda: {}", s.message()),
    };
    loop {
        match stream.message().await {
            Ok(Some(u)) => match Lambda::from_update(&u) {
                Ok(l) => {
                    backoff.reset();
                    on(Watched::Value(l));
                }
                Err(why) => tracing::warn!(%why, version = u.version, "λ update ignored"),
            },
            Ok(None) => return "the coordinator ended the stream".to_string(),
            Err(s) => return format!("the stream failed: {}", s.message()),
        }
    }
}

/// An episode summary on the wire, under this process's `incarnation`.
pub fn summary_to_pb(s: &EpisodeSummary, incarnation: u64) -> pb::EpisodeSummary {
    pb::EpisodeSummary {
        incarnation,
        actor_id: s.actor_id.clone(),
        episode_id: s.episode_id,
        disc_f_active: s.disc_f_active,
        disc_active: s.disc_active,
        final_jfi: s.final_jfi,
        success: s.success,
        ret: s.ret,
        length: s.length,
        lambda_version: s.lambda_version,
    }
}

/// What became of one batch ([`ReportClient::send`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Sent {
    /// Counted (or found counted before: a retry is a duplicate).
    Delivered(pb::ReportEpisodesResponse),
    /// Refused for good (invalid, or out of window under a fresh incarnation too): retrying
    /// it would block every later batch.
    Dropped(String),
    /// Out of this incarnation's id window, or a retired incarnation: nothing was counted,
    /// and the client moved to a new incarnation — send the same batch again.
    Resend,
    /// Unreachable, timed out or unavailable: back off and send it again.
    Retry(String),
}

/// The credentials were refused: no report of this process can ever count.
#[derive(Debug, thiserror::Error)]
#[error("the coordinator refused this process's reports: {0}")]
pub struct Unauthorized(pub String);

/// The reporting side of one process: a lazily (re)connected client, the bearer token, and
/// the incarnation the coordinator deduplicates under (renewed when it refuses the ids).
#[derive(Debug)]
pub struct ReportClient {
    endpoint: Endpoint,
    client: Option<DualCoordinatorClient<Channel>>,
    auth: Option<MetadataValue<Ascii>>,
    incarnation: u64,
    /// A new incarnation that has had no batch through yet.
    fresh: bool,
    /// Times the incarnation was renewed.
    pub renewed: u64,
}

impl ReportClient {
    /// `token`: the coordinator's bearer token, if it has one.
    pub fn new(endpoint: Endpoint, token: Option<&str>, incarnation: u64) -> Result<Self, String> {
        let auth = token
            .map(|t| MetadataValue::try_from(format!("Bearer {t}")))
            .transpose()
            .map_err(|_| "the auth token is not a valid header value".to_string())?;
        Ok(Self {
            endpoint,
            client: None,
            auth,
            incarnation,
            fresh: false,
            renewed: 0,
        })
    }

    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// Sends `batch` once (each call at most `timeout`).
    pub async fn send(
        &mut self,
        batch: &[EpisodeSummary],
        timeout: Duration,
    ) -> Result<Sent, Unauthorized> {
        let client = match &mut self.client {
            Some(c) => c,
            None => match self.endpoint.connect(Some(timeout)).await {
                Ok(c) => self.client.insert(c),
                Err(e) => return Ok(Sent::Retry(e.to_string())),
            },
        };
        let mut req = tonic::Request::new(pb::ReportEpisodesRequest {
            episodes: batch
                .iter()
                .map(|s| summary_to_pb(s, self.incarnation))
                .collect(),
        });
        if let Some(v) = &self.auth {
            req.metadata_mut().insert("authorization", v.clone());
        }
        let status = match client.report_episodes(req).await {
            Ok(resp) => {
                self.fresh = false;
                return Ok(Sent::Delivered(resp.into_inner()));
            }
            Err(s) => s,
        };
        use tonic::Code;
        Ok(match status.code() {
            Code::Unauthenticated | Code::PermissionDenied => {
                return Err(Unauthorized(status.message().to_string()));
            }
            Code::OutOfRange | Code::FailedPrecondition if self.fresh => Sent::Dropped(format!(
                "refused under a new incarnation too: {}",
                status.message()
            )),
            Code::OutOfRange | Code::FailedPrecondition => {
                let old = self.incarnation;
                self.incarnation = new_incarnation();
                self.fresh = true;
                self.renewed += 1;
                tracing::warn!(
                    old,
                    incarnation = self.incarnation,
                    reason = status.message(),
                    "the coordinator refused the incarnation's ids; resending under a new one"
                );
                Sent::Resend
            }
            Code::InvalidArgument => Sent::Dropped(status.message().to_string()),
            code => {
                self.client = None;
                Sent::Retry(format!("{code:?}: {}", status.message()))
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_get_a_scheme_and_address_files_are_reread() {
        assert_eq!(
            Endpoint::Url(" 127.0.0.1:5 ".into()).url().unwrap(),
            "http://127.0.0.1:5"
        );
        assert_eq!(
            Endpoint::Url("http://h:1".into()).url().unwrap(),
            "http://h:1"
        );
        let p = std::env::temp_dir().join(format!("fairgne-endpoint-{}", std::process::id()));
        std::fs::write(&p, "127.0.0.1:5000\n").unwrap();
        let e = Endpoint::AddrFile(p.clone());
        assert_eq!(e.url().unwrap(), "http://127.0.0.1:5000");
        std::fs::write(&p, "127.0.0.1:6000").unwrap();
        assert_eq!(e.url().unwrap(), "http://127.0.0.1:6000");
        std::fs::write(&p, "  \n").unwrap();
        assert!(matches!(e.url(), Err(EndpointError::Empty)));
        std::fs::remove_file(&p).unwrap();
        assert!(matches!(e.url(), Err(EndpointError::AddrFile { .. })));
    }

    #[test]
    fn lambda_updates_out_of_range_are_refused_by_the_one_rule() {
        let ok = pb::LambdaUpdate {
            lambda: 0.5,
            version: 3,
            tau: 0.85,
            gamma: 0.99,
            updates: 7,
        };
        let l = Lambda::from_update(&ok).unwrap();
        assert_eq!(
            (l.lambda, l.version, l.tau, l.gamma, l.updates),
            (0.5, 3, 0.85, 0.99, 7)
        );
        for (bad, what) in [
            (pb::LambdaUpdate { lambda: -0.1, ..ok }, "λ = -0.1"),
            (
                pb::LambdaUpdate {
                    lambda: f64::NAN,
                    ..ok
                },
                "λ = NaN",
            ),
            (
                pb::LambdaUpdate {
                    lambda: f64::INFINITY,
                    ..ok
                },
                "λ = inf",
            ),
            (pb::LambdaUpdate { tau: 0.0, ..ok }, "τ = 0"),
            (pb::LambdaUpdate { tau: 1.5, ..ok }, "τ = 1.5"),
            (pb::LambdaUpdate { gamma: 0.0, ..ok }, "γ = 0"),
            (pb::LambdaUpdate { gamma: 1.01, ..ok }, "γ = 1.01"),
        ] {
            let e = Lambda::from_update(&bad).unwrap_err();
            assert!(e.contains(what), "{what}: {e}");
        }
    }
}
