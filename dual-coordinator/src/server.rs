//! The coordinator's server: its state restored from the state directory (or fresh), the
//! metrics endpoint, and the gRPC service behind the shared connection limits.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use fairgne_core::dual::DualState;
use fairgne_core::shutdown::Shutdown;
use fairgne_proto::v1::dual_coordinator_server::DualCoordinatorServer;

use crate::metrics;
use crate::service::{self, Service, Shared};
use crate::settings::Settings;
use crate::state::Coordinator;
use crate::store::Store;

fn write_atomically(path: &Path, text: &str) -> anyhow::Result<()> {
    fairgne_core::durable::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// The coordinator from its state directory's snapshot and log, or a fresh one.
fn restore_or_new(settings: &Settings, store: &mut Option<Store>) -> anyhow::Result<Coordinator> {
    let mut coord = restore_or_new_state(settings, store)?;
    if let Some(path) = &settings.resume_dual {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading --resume-dual {}", path.display()))?;
        let dual: DualState = serde_json::from_str(&text)
            .with_context(|| format!("parsing --resume-dual {}", path.display()))?;
        let (have, given) = (coord.controller.version(), dual.version);
        if given > have {
            coord.adopt_dual(dual).with_context(|| {
                format!("--resume-dual {} does not fit the config", path.display())
            })?;
            tracing::info!(
                lambda = coord.controller.lambda(),
                version = given,
                replaced_version = have,
                "continuing the run's multiplier from its checkpoint"
            );
        } else {
            tracing::info!(
                state_version = have,
                checkpoint_version = given,
                "the state is as new as the checkpoint's multiplier or newer; keeping it"
            );
        }
    }
    Ok(coord)
}

fn restore_or_new_state(
    settings: &Settings,
    store: &mut Option<Store>,
) -> anyhow::Result<Coordinator> {
    let coord = match store.as_mut().map(Store::load).transpose()?.flatten() {
        Some(p) => {
            let path = store.as_ref().map(Store::path).unwrap_or_default();
            let mut saved = p.config.clone();
            saved.tau = settings.dual.tau;
            if saved != settings.dual {
                tracing::warn!(
                    saved = ?p.config,
                    now = ?settings.dual,
                    "dual config differs from the one the state was written under; using the new one"
                );
            }
            let c = Coordinator::from_persisted(settings.dual.clone(), settings.limits(), p)
                .with_context(|| {
                    format!("state file {} does not fit the config", path.display())
                })?;
            tracing::info!(
                path = %path.display(),
                lambda = c.controller.lambda(),
                version = c.controller.version(),
                accepted = c.counters.accepted,
                "resumed"
            );
            c
        }
        None => {
            if store.is_none() {
                tracing::warn!("no --state-dir: state is kept in memory only and lost on exit");
            }
            Coordinator::new(settings.dual.clone(), settings.limits())?
        }
    };
    Ok(coord)
}

/// Server reflection, v1 and v1alpha, so grpcurl needs no `.proto` files.
fn reflection_services() -> anyhow::Result<(
    tonic_reflection::server::v1::ServerReflectionServer<
        impl tonic_reflection::server::v1::ServerReflection,
    >,
    tonic_reflection::server::v1alpha::ServerReflectionServer<
        impl tonic_reflection::server::v1alpha::ServerReflection,
    >,
)> {
    let v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(fairgne_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("building the reflection service")?;
    let v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(fairgne_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .context("building the reflection service")?;
    Ok((v1, v1alpha))
}

/// Serves until `stop`: the state restored, the metrics endpoint and the gRPC server up,
/// the state written once more at the end.
pub async fn run(settings: Settings, stop: Shutdown) -> anyhow::Result<()> {
    let shared = open_state(&settings, &stop).await?;
    let listener = tokio::net::TcpListener::bind(settings.listen)
        .await
        .with_context(|| format!("binding {}", settings.listen))?;
    let addr = listener.local_addr().context("reading the bound address")?;
    if let Some(maddr) = settings.metrics_addr {
        serve_metrics(maddr, &shared, &stop).await?;
    }

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<DualCoordinatorServer<Service>>().await;
    let (reflection_v1, reflection_v1alpha) = reflection_services()?;
    let incoming = fairgne_proto::listener::incoming(
        listener,
        settings.conn_limits(),
        shared.connections.clone(),
        stop.clone(),
    );
    announce(&settings, addr, &shared)?;

    let shutdown = async move {
        // Also ends the WatchLambda streams, which would otherwise hold the server open.
        stop.requested().await;
        health
            .set_not_serving::<DualCoordinatorServer<Service>>()
            .await;
    };
    let service = DualCoordinatorServer::new(Service::new(shared.clone()))
        .max_decoding_message_size(settings.max_request_bytes);
    grpc_server(&settings)?
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(service)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
        .context("serving gRPC")?;
    finish(&shared).await
}

/// The bearer token, the durable store and the coordinator restored from it (or fresh), with
/// the resolved settings written beside the state and the state file written once now (a
/// fresh directory gets one, an unwritable one fails at start).
async fn open_state(settings: &Settings, stop: &Shutdown) -> anyhow::Result<Arc<Shared>> {
    let token = settings
        .auth_token_file
        .as_deref()
        .map(|p| fairgne_proto::auth::read_token(p, "--auth-token-file"))
        .transpose()
        .map_err(anyhow::Error::msg)?;
    let mut store = settings.state_dir.as_deref().map(Store::open).transpose()?;
    let coord = restore_or_new(settings, &mut store)?;
    if let Some(dir) = &settings.state_dir {
        let resolved = toml::to_string(settings).context("serialising the resolved config")?;
        write_atomically(&dir.join("coordinator.resolved.toml"), &resolved)?;
    }
    let shared = Shared::new(coord, store, token, stop.clone(), settings.max_subscribers);
    tokio::spawn(service::persist_loop(shared.clone()));
    shared
        .flush()
        .await
        .map_err(|e| anyhow::anyhow!("{}", e.message()))?;
    Ok(shared)
}

/// The Prometheus endpoint on `maddr`, announced on stdout.
async fn serve_metrics(
    maddr: SocketAddr,
    shared: &Arc<Shared>,
    stop: &Shutdown,
) -> anyhow::Result<()> {
    let ml = tokio::net::TcpListener::bind(maddr)
        .await
        .with_context(|| format!("binding metrics address {maddr}"))?;
    let bound = ml.local_addr().context("reading the metrics address")?;
    tracing::info!(addr = %bound, "metrics endpoint up");
    println!("metrics on {bound}");
    tokio::spawn(fairgne_service::metrics::serve(
        ml,
        metrics::renderer(shared.clone()),
        stop.clone(),
    ));
    Ok(())
}

/// The bound address, in `--addr-file` first (whoever sees the line may rely on the file
/// too) and then on stdout.
fn announce(settings: &Settings, addr: SocketAddr, shared: &Shared) -> anyhow::Result<()> {
    if let Some(path) = &settings.addr_file {
        write_atomically(path, &format!("{addr}\n"))?;
    }
    println!("listening on {addr}");
    let (lambda, version) = {
        let g = shared.lock();
        (g.coord.controller.lambda(), g.coord.controller.version())
    };
    tracing::info!(
        %addr,
        lambda,
        version,
        auth = settings.auth_token_file.is_some(),
        "coordinator serving"
    );
    Ok(())
}

/// The server's TLS and HTTP/2 limits.
fn grpc_server(settings: &Settings) -> anyhow::Result<tonic::transport::Server> {
    let mut server = tonic::transport::Server::builder();
    if let (Some(cert), Some(key)) = (&settings.tls_cert, &settings.tls_key) {
        let read =
            |p: &PathBuf| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
        let ca = settings.tls_client_ca.as_ref().map(read).transpose()?;
        let tls = fairgne_proto::auth::server_tls(read(cert)?, read(key)?, ca);
        server = server.tls_config(tls).context("TLS")?;
    }
    let keepalive = Duration::from_secs(settings.keepalive_s);
    Ok(server
        // tonic's default is no limit (it overrides hyper's 200); each stream can hold a
        // request window of buffered bytes, so this bounds memory per connection.
        .max_concurrent_streams(Some(settings.max_streams))
        .initial_stream_window_size(Some(64 << 10))
        .initial_connection_window_size(Some(1 << 20))
        .http2_max_header_list_size(Some(16 << 10))
        .http2_max_pending_accept_reset_streams(Some(64))
        .http2_keepalive_interval(Some(keepalive))
        .http2_keepalive_timeout(Some(keepalive)))
}

/// The final state write, and the last log line.
async fn finish(shared: &Shared) -> anyhow::Result<()> {
    shared
        .flush()
        .await
        .map_err(|e| anyhow::anyhow!("final state write: {}", e.message()))?;
    let g = shared.lock();
    tracing::info!(
        lambda = g.coord.controller.lambda(),
        version = g.coord.controller.version(),
        accepted = g.coord.counters.accepted,
        "stopped"
    );
    Ok(())
}
