//! The run's own TLS material (`RUN/tls/`), made by a launcher that serves actors on other
//! hosts (`fairgne train --serve-remote HOST`, which `fairgne train --slurm` runs on its first
//! node): a CA made for this start of the run (its key is never written, so nothing else can
//! be signed by it), a server certificate for the coordinator and the learner's gRPC stream
//! (the node's name and address, and loopback), one client certificate for every client
//! (the learner and the actors) and a bearer token. The run folder is the cluster's shared
//! filesystem: the remote actors read the same files.

use std::io::Read as _;
use std::net::IpAddr;
use std::os::unix::fs::OpenOptionsExt as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose, SanType,
};

/// The files of `RUN/tls/`.
#[derive(Debug, Clone)]
pub struct RunTls {
    pub ca: PathBuf,
    pub server_cert: PathBuf,
    pub server_key: PathBuf,
    pub client_cert: PathBuf,
    pub client_key: PathBuf,
    pub token: PathBuf,
}

impl RunTls {
    /// Where the files of `run` are (made or not).
    pub fn of(run: &Path) -> Self {
        let d = run.join("tls");
        Self {
            ca: d.join("ca.pem"),
            server_cert: d.join("server.pem"),
            server_key: d.join("server.key"),
            client_cert: d.join("client.pem"),
            client_key: d.join("client.key"),
            token: d.join("token"),
        }
    }
}

fn tls_err(e: rcgen::Error) -> anyhow::Error {
    anyhow::anyhow!("making a certificate: {e}")
}

/// Writes `text` readable by this user only (keys, the token).
fn write_private(path: &Path, text: &str) -> anyhow::Result<()> {
    let _ = std::fs::remove_file(path);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("creating {}", path.display()))?;
    std::io::Write::write_all(&mut f, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

fn random_token() -> anyhow::Result<String> {
    let mut bytes = [0u8; 32];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .context("reading /dev/urandom for the run's token")?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// A leaf certificate for `sans` signed by `issuer`: (certificate PEM, key PEM).
fn leaf(
    issuer: &Issuer<'_, KeyPair>,
    name: &str,
    sans: Vec<SanType>,
    purpose: ExtendedKeyUsagePurpose,
) -> anyhow::Result<(String, String)> {
    let mut p = CertificateParams::new(Vec::<String>::new()).map_err(tls_err)?;
    p.distinguished_name.push(DnType::CommonName, name);
    p.subject_alt_names = sans;
    p.extended_key_usages = vec![purpose];
    p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    let key = KeyPair::generate().map_err(tls_err)?;
    let cert = p.signed_by(&key, issuer).map_err(tls_err)?;
    Ok((cert.pem(), key.serialize_pem()))
}

fn dns(name: &str) -> anyhow::Result<SanType> {
    Ok(SanType::DnsName(name.try_into().map_err(
        |e: rcgen::Error| anyhow::anyhow!("{name:?} is not a DNS name for a certificate: {e}"),
    )?))
}

/// Makes a fresh CA, the server certificate for `host` at `ip`, the client certificate and
/// the token in `RUN/tls/`, replacing what an earlier start made.
pub fn make_run_tls(run: &Path, host: &str, ip: IpAddr) -> anyhow::Result<RunTls> {
    let files = RunTls::of(run);
    let dir = run.join("tls");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut ca = CertificateParams::new(Vec::<String>::new()).map_err(tls_err)?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, format!("fairgne run CA ({host})"));
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let ca_key = KeyPair::generate().map_err(tls_err)?;
    let ca_pem = ca.self_signed(&ca_key).map_err(tls_err)?.pem();
    let issuer = Issuer::new(ca, ca_key);
    let mut sans = vec![
        dns(host)?,
        dns("localhost")?,
        SanType::IpAddress(ip),
        SanType::IpAddress(IpAddr::from([127, 0, 0, 1])),
    ];
    sans.dedup();
    let (server, server_key) = leaf(&issuer, host, sans, ExtendedKeyUsagePurpose::ServerAuth)?;
    let (client, client_key) = leaf(
        &issuer,
        "fairgne client",
        Vec::new(),
        ExtendedKeyUsagePurpose::ClientAuth,
    )?;
    std::fs::write(&files.ca, ca_pem).context("writing the CA certificate")?;
    std::fs::write(&files.server_cert, server).context("writing the server certificate")?;
    write_private(&files.server_key, &server_key)?;
    std::fs::write(&files.client_cert, client).context("writing the client certificate")?;
    write_private(&files.client_key, &client_key)?;
    write_private(&files.token, &format!("{}\n", random_token()?))?;
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_run_gets_a_ca_two_certificates_and_a_private_token() {
        let dir = std::env::temp_dir().join(format!("fairgne-certs-{}", std::process::id()));
        let t = make_run_tls(&dir, "node-1", "10.0.0.7".parse().unwrap()).unwrap();
        for p in [&t.ca, &t.server_cert, &t.client_cert] {
            let text = std::fs::read_to_string(p).unwrap();
            assert!(text.starts_with("-----BEGIN CERTIFICATE-----"), "{p:?}");
        }
        use std::os::unix::fs::PermissionsExt as _;
        for p in [&t.server_key, &t.client_key, &t.token] {
            let mode = std::fs::metadata(p).unwrap().permissions().mode();
            assert_eq!(mode & 0o077, 0, "{p:?} is readable by others: {mode:o}");
        }
        let token = std::fs::read_to_string(&t.token).unwrap();
        assert_eq!(token.trim().len(), 64);
        let again = make_run_tls(&dir, "node-1", "10.0.0.7".parse().unwrap()).unwrap();
        assert_ne!(std::fs::read_to_string(&again.token).unwrap(), token);
        assert!(dns("nœud").is_err(), "a name that is not ASCII");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
