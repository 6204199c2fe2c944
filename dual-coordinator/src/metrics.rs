//! The coordinator's page for the shared `/metrics` endpoint (`fairgne_service::metrics`).

use std::sync::Arc;
use std::sync::atomic::Ordering;

use fairgne_service::metrics::{Page, Render};

use crate::service::Shared;

pub fn render(shared: &Shared) -> String {
    let subscribers = shared.subscribers.load(Ordering::Relaxed);
    let unauthenticated = shared.unauthenticated.load(Ordering::Relaxed);
    let g = shared.lock();
    let c = &g.coord;
    let k = &c.counters;
    // The names below are written out whole (grep finds them).
    let mut page = Page::new("");
    let mut metric =
        |name: &str, kind, help, samples: &[(&str, f64)]| page.metric(name, kind, help, samples);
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
    connections(&mut page, shared);
    page.finish()
}

/// The accept loop's counts (`fairgne_proto::listener`).
fn connections(page: &mut Page, shared: &Shared) {
    let c = &shared.connections;
    page.metric(
        "fairgne_dual_connections_total",
        "counter",
        "TCP connections by outcome (accepted, or closed: refused at a limit, evicted in the handshake, timed out)",
        &c.outcomes(),
    );
    page.one(
        "fairgne_dual_connections_open",
        "gauge",
        "TCP connections open now",
        c.open.load(Ordering::Relaxed) as f64,
    );
}

/// What the endpoint renders at each scrape.
pub fn renderer(shared: Arc<Shared>) -> Render {
    Arc::new(move || render(&shared))
}
