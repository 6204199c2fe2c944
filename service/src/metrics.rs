//! The Prometheus `/metrics` endpoint of every fairgne service: a page in the text
//! exposition format ([`Page`]) rendered fresh for each scrape, served over HTTP/1.1 by
//! hyper (already in the build through tonic) — `GET /metrics` gets the page, any other
//! path 404, any other method 405.

use std::convert::Infallible;
use std::fmt::Write as _;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use fairgne_core::shutdown::Shutdown;
use http_body_util::Full;
use hyper::{Method, Request, Response, StatusCode};

/// What a scrape shows: called once per request.
pub type Render = Arc<dyn Fn() -> String + Send + Sync>;

/// One page of metrics, every name under `prefix`.
#[derive(Debug)]
pub struct Page {
    prefix: &'static str,
    out: String,
}

impl Page {
    pub fn new(prefix: &'static str) -> Self {
        Self {
            prefix,
            out: String::new(),
        }
    }

    /// `# HELP`, `# TYPE` (`counter` or `gauge`) and one line per (labels, value); labels
    /// are written as given (`{stat="jfi"}`, or empty).
    pub fn metric<L: AsRef<str>>(
        &mut self,
        name: &str,
        kind: &str,
        help: &str,
        samples: &[(L, f64)],
    ) {
        let p = self.prefix;
        let _ = writeln!(self.out, "# HELP {p}{name} {help}");
        let _ = writeln!(self.out, "# TYPE {p}{name} {kind}");
        for (labels, v) in samples {
            let _ = writeln!(self.out, "{p}{name}{} {v}", labels.as_ref());
        }
    }

    /// A metric with one unlabelled sample.
    pub fn one(&mut self, name: &str, kind: &str, help: &str, v: f64) {
        self.metric(name, kind, help, &[("", v)]);
    }

    pub fn finish(self) -> String {
        self.out
    }
}

fn respond(req: &Request<hyper::body::Incoming>, render: &Render) -> Response<Full<Bytes>> {
    let (status, body) = match (req.method(), req.uri().path()) {
        (&Method::GET, "/metrics") => (StatusCode::OK, render()),
        (&Method::GET, _) => (
            StatusCode::NOT_FOUND,
            "not found; try /metrics\n".to_string(),
        ),
        _ => (StatusCode::METHOD_NOT_ALLOWED, "only GET\n".to_string()),
    };
    let mut resp = Response::new(Full::new(Bytes::from(body)));
    *resp.status_mut() = status;
    resp.headers_mut().insert(
        hyper::header::CONTENT_TYPE,
        hyper::header::HeaderValue::from_static("text/plain; version=0.0.4"),
    );
    resp
}

/// Serves `render` on `listener` until `stop`. A connection gets 10 s.
pub async fn serve(listener: tokio::net::TcpListener, render: Render, stop: Shutdown) {
    loop {
        let (sock, peer) = tokio::select! {
            () = stop.requested() => return,
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!(error = %e, "metrics accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
        };
        let render = render.clone();
        tokio::spawn(async move {
            let service = hyper::service::service_fn(move |req| {
                let resp = respond(&req, &render);
                async move { Ok::<_, Infallible>(resp) }
            });
            let conn = hyper::server::conn::http1::Builder::new()
                .keep_alive(false)
                .serve_connection(hyper_util::rt::TokioIo::new(sock), service);
            match tokio::time::timeout(Duration::from_secs(10), conn).await {
                Ok(Err(e)) => tracing::debug!(%peer, error = %e, "metrics connection failed"),
                Err(_) => tracing::debug!(%peer, "metrics connection timed out"),
                Ok(Ok(())) => {}
            }
        });
    }
}

/// [`serve`] on a thread of its own (for a process without a runtime); binds `addr` first
/// and returns the bound address.
pub fn serve_on_thread(
    addr: SocketAddr,
    render: Render,
    stop: Shutdown,
) -> std::io::Result<SocketAddr> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let listener = rt.block_on(tokio::net::TcpListener::bind(addr))?;
    let bound = listener.local_addr()?;
    std::thread::Builder::new()
        .name("metrics".to_string())
        .spawn(move || rt.block_on(serve(listener, render, stop)))?;
    Ok(bound)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read as _, Write as _};

    #[test]
    fn a_page_has_help_type_and_samples_under_its_prefix() {
        let mut p = Page::new("x_");
        p.one("up", "gauge", "is up", 1.0);
        p.metric(
            "events_total",
            "counter",
            "events",
            &[("{k=\"a\"}", 2.0), ("{k=\"b\"}", 0.5)],
        );
        assert_eq!(
            p.finish(),
            "# HELP x_up is up\n# TYPE x_up gauge\nx_up 1\n\
             # HELP x_events_total events\n# TYPE x_events_total counter\n\
             x_events_total{k=\"a\"} 2\nx_events_total{k=\"b\"} 0.5\n"
        );
    }

    fn get(addr: SocketAddr, head: &str) -> String {
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        write!(s, "{head}\r\nhost: x\r\nconnection: close\r\n\r\n").unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    }

    #[test]
    fn the_endpoint_serves_the_page_404s_other_paths_and_stops() {
        let stop = Shutdown::new();
        let render: Render = Arc::new(|| "x_up 1\n".to_string());
        let addr = serve_on_thread("127.0.0.1:0".parse().unwrap(), render, stop.clone()).unwrap();
        let ok = get(addr, "GET /metrics HTTP/1.1");
        assert!(ok.starts_with("HTTP/1.1 200 OK"), "{ok}");
        assert!(
            ok.contains("content-type: text/plain; version=0.0.4"),
            "{ok}"
        );
        assert!(ok.ends_with("\r\n\r\nx_up 1\n"), "{ok}");
        assert!(get(addr, "GET /nope HTTP/1.1").starts_with("HTTP/1.1 404"));
        assert!(get(addr, "POST /metrics HTTP/1.1").starts_with("HTTP/1.1 405"));
        stop.request();
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        while std::net::TcpStream::connect(addr).is_ok() {
            assert!(
                std::time::Instant::now() < deadline,
                "still listening after stop"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}
