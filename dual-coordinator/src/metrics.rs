//! A minimal Prometheus text endpoint (`GET /metrics`), HTTP/1.1 on a plain tokio socket:
//! one small page per request does not justify an HTTP framework.

use std::fmt::Write as _;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;

use crate::service::Shared;

pub fn render(shared: &Shared) -> String {
    let subscribers = shared.subscribers.load(Ordering::Relaxed);
    let unauthenticated = shared.unauthenticated.load(Ordering::Relaxed);
    let g = shared.lock();
    let c = &g.coord;
    let k = &c.counters;
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, samples: &[(&str, f64)]| {
        let _ = writeln!(out, "# HELP {name} {help}");
        let _ = writeln!(out, "# TYPE {name} {kind}");
        for (labels, v) in samples {
            let _ = writeln!(out, "{name}{labels} {v}");
        }
    };
    metric(
        "fairgne_dual_lambda",
        "gauge",
        "current multiplier lambda",
        &[("", c.controller.lambda())],
    );
    metric(
        "fairgne_dual_version",
        "gauge",
        "version of (lambda, tau)",
        &[("", c.controller.version() as f64)],
    );
    metric(
        "fairgne_dual_tau",
        "gauge",
        "effective fairness threshold tau",
        &[("", c.controller.tau())],
    );
    metric(
        "fairgne_dual_episodes_total",
        "counter",
        "episode reports by outcome",
        &[
            ("{outcome=\"accepted\"}", k.accepted as f64),
            ("{outcome=\"duplicate\"}", k.duplicates as f64),
            ("{outcome=\"refused\"}", k.refused_episodes as f64),
        ],
    );
    metric(
        "fairgne_dual_batches_refused_total",
        "counter",
        "report batches refused whole",
        &[("", k.refused_batches as f64)],
    );
    metric(
        "fairgne_dual_updates_total",
        "counter",
        "dual updates applied",
        &[("", c.controller.state().updates as f64)],
    );
    metric(
        "fairgne_dual_pending_episodes",
        "gauge",
        "accepted episodes waiting for the next update",
        &[("", c.controller.state().pending.len() as f64)],
    );
    metric(
        "fairgne_dual_subscribers",
        "gauge",
        "open WatchLambda streams",
        &[("", subscribers as f64)],
    );
    metric(
        "fairgne_dual_unauthenticated_total",
        "counter",
        "write calls refused for a missing or wrong token (since start)",
        &[("", unauthenticated as f64)],
    );
    out
}

async fn handle(mut sock: TcpStream, shared: Arc<Shared>) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    // Read the request head only; anything past 8 KiB is not a scrape.
    while !buf.windows(4).any(|w| w == b"\r\n\r\n") {
        let n = sock.read(&mut chunk).await?;
        if n == 0 || buf.len() + n > 8192 {
            return Ok(());
        }
        buf.extend_from_slice(&chunk[..n]);
    }
    let line = buf.split(|&b| b == b'\r').next().unwrap_or_default();
    let mut parts = line.split(|&b| b == b' ');
    let (method, path) = (parts.next(), parts.next());
    let (status, body) = match (method, path) {
        (Some(b"GET"), Some(b"/metrics")) => ("200 OK", render(&shared)),
        (Some(b"GET"), _) => ("404 Not Found", "not found; try /metrics\n".to_string()),
        _ => ("405 Method Not Allowed", "only GET\n".to_string()),
    };
    let head = format!(
        "HTTP/1.1 {status}\r\ncontent-type: text/plain; version=0.0.4\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        body.len()
    );
    sock.write_all(head.as_bytes()).await?;
    sock.write_all(body.as_bytes()).await?;
    sock.shutdown().await
}

pub async fn serve(listener: TcpListener, shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    loop {
        tokio::select! {
            () = async { let _ = stop.wait_for(|s| *s).await; } => return,
            accepted = listener.accept() => match accepted {
                Ok((sock, peer)) => {
                    let shared = shared.clone();
                    tokio::spawn(async move {
                        let r = tokio::time::timeout(Duration::from_secs(10), handle(sock, shared)).await;
                        if let Ok(Err(e)) = r {
                            tracing::debug!(%peer, error = %e, "metrics connection failed");
                        }
                    });
                }
                Err(e) => {
                    tracing::warn!(error = %e, "metrics accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
        }
    }
}
