//! The bearer token a fairgne gRPC server may require (`authorization: Bearer <token>`):
//! the coordinator of its writers, the learner of remote actors. One check for both, and one
//! way to read the token file for all three binaries.

use std::path::{Path, PathBuf};

use tonic::metadata::MetadataMap;
use tonic::transport::{Certificate, ClientTlsConfig, Identity};

/// A PEM file named by `flag`, read whole (the error names the flag and the path).
pub fn read_pem(path: &Path, flag: &str) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("reading {flag} {}: {e}", path.display()))
}

/// The rule both servers keep: plaintext only on a loopback address, unless `insecure` (a
/// private network) says otherwise. `tls_flags` and `insecure_flag` name the serving
/// binary's own flags in the error.
pub fn check_plaintext(
    addr: std::net::SocketAddr,
    tls: bool,
    insecure: bool,
    tls_flags: &str,
    insecure_flag: &str,
) -> Result<(), String> {
    if addr.ip().is_loopback() || tls || insecure {
        return Ok(());
    }
    Err(format!(
        "{addr} is not a loopback address: give it TLS ({tls_flags}) or pass {insecure_flag} \
         to serve plaintext anyway"
    ))
}

/// A server's TLS: its certificate chain and key, and for mutual TLS the CA whose
/// certificates clients must present (both servers build it here).
pub fn server_tls(
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
    client_ca_pem: Option<Vec<u8>>,
) -> tonic::transport::ServerTlsConfig {
    let cfg =
        tonic::transport::ServerTlsConfig::new().identity(Identity::from_pem(cert_pem, key_pem));
    match client_ca_pem {
        Some(ca) => cfg.client_ca_root(Certificate::from_pem(ca)),
        None => cfg,
    }
}

/// The bearer token in the file `flag` names: surrounding whitespace (a trailing newline)
/// dropped; what is left must be one run of visible ASCII characters, the only ones an
/// `authorization` header carries. The same rule on the coordinator, the learner and the
/// actor, so a token one of them accepts works on the others.
pub fn read_token(path: &Path, flag: &str) -> Result<String, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("reading {flag} {}: {e}", path.display()))?;
    let token = text.trim();
    if token.is_empty() {
        return Err(format!("{flag} {} holds no token", path.display()));
    }
    if !token.chars().all(|c| c.is_ascii_graphic()) {
        return Err(format!(
            "{flag} {}: the token must be one run of visible ASCII characters (no spaces, \
             control or non-ASCII characters inside it)",
            path.display()
        ));
    }
    Ok(token.to_string())
}

/// The flags of a coordinator client (the learner, an actor) for TLS to the coordinator.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct CoordinatorTlsArgs {
    /// TLS to the coordinator: the CA certificate (PEM) that signed its certificate
    /// (`--coordinator` then defaults to https).
    #[arg(long, env = "FAIRGNE_COORDINATOR_TLS_CA")]
    pub coordinator_tls_ca: Option<PathBuf>,
    /// Mutual TLS to the coordinator: this process's certificate and key (PEM).
    #[arg(long, env = "FAIRGNE_COORDINATOR_TLS_CERT", requires_all = ["coordinator_tls_key", "coordinator_tls_ca"])]
    pub coordinator_tls_cert: Option<PathBuf>,
    #[arg(
        long,
        env = "FAIRGNE_COORDINATOR_TLS_KEY",
        requires = "coordinator_tls_cert"
    )]
    pub coordinator_tls_key: Option<PathBuf>,
}

impl CoordinatorTlsArgs {
    /// Makes this process's coordinator connections use the TLS the flags give (none: no
    /// change).
    pub fn apply(&self) -> Result<(), String> {
        let Some(ca) = &self.coordinator_tls_ca else {
            return Ok(());
        };
        let identity = match (&self.coordinator_tls_cert, &self.coordinator_tls_key) {
            (Some(c), Some(k)) => Some((
                read_pem(c, "--coordinator-tls-cert")?,
                read_pem(k, "--coordinator-tls-key")?,
            )),
            _ => None,
        };
        let tls = client_tls(read_pem(ca, "--coordinator-tls-ca")?, identity, None);
        crate::client::use_coordinator_tls(tls);
        Ok(())
    }
}

/// A client's TLS: trust `ca_pem` (the CA of the server's certificate), present
/// `identity` (certificate and key, PEM) for mutual TLS, and check the server's certificate
/// against `domain` (default: the address's host). The learner's remote actors and every
/// coordinator client build theirs here.
pub fn client_tls(
    ca_pem: Vec<u8>,
    identity: Option<(Vec<u8>, Vec<u8>)>,
    domain: Option<String>,
) -> ClientTlsConfig {
    let mut cfg = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca_pem));
    if let Some((cert, key)) = identity {
        cfg = cfg.identity(Identity::from_pem(cert, key));
    }
    if let Some(d) = domain {
        cfg = cfg.domain_name(d);
    }
    cfg
}

/// What a request's `authorization` header presented against `token`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Presented {
    Valid,
    /// A bearer token, not this one.
    Wrong,
    /// No (readable) bearer header at all.
    Missing,
}

/// Checks the request's bearer token against `token`, in time independent of where they
/// differ.
pub fn check_bearer(metadata: &MetadataMap, token: &str) -> Presented {
    let presented = metadata
        .get("authorization")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    match presented {
        Some(t) if constant_time_eq(t.as_bytes(), token.as_bytes()) => Presented::Valid,
        Some(_) => Presented::Wrong,
        None => Presented::Missing,
    }
}

/// Compares without an early exit, so the time taken does not leak the token's prefix.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_compare_exactly() {
        assert!(constant_time_eq(b"secret", b"secret"));
        assert!(!constant_time_eq(b"secret", b"secreT"));
        assert!(!constant_time_eq(b"secret", b"secret2"));
        assert!(!constant_time_eq(b"", b"x"));
        let mut m = MetadataMap::new();
        assert_eq!(check_bearer(&m, "s3"), Presented::Missing);
        m.insert("authorization", "Bearer s4".parse().unwrap());
        assert_eq!(check_bearer(&m, "s3"), Presented::Wrong);
        m.insert("authorization", "Bearer s3".parse().unwrap());
        assert_eq!(check_bearer(&m, "s3"), Presented::Valid);
        m.insert("authorization", "Basic s3".parse().unwrap());
        assert_eq!(check_bearer(&m, "s3"), Presented::Missing);
    }
}
