//! Finding and connecting to the dual coordinator — shared by the actor and the learner.

use std::path::PathBuf;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use tonic::transport::{Channel, Endpoint as TonicEndpoint};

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
        Ok(if raw.contains("://") {
            raw
        } else {
            format!("http://{raw}")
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
}
