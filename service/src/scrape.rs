//! Reading a `/metrics` page back (the launcher's progress line, the integration tests): one
//! plain HTTP/1.1 GET and one parser of the text exposition format, so both read what
//! [`Page`](crate) writes the same way. std only (no feature needed).

use std::collections::HashMap;
use std::io::{Read as _, Write as _};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// `GET path` from `addr`: the whole response, headers included ([`parse`] skips them).
/// `timeout` bounds the connect and each read.
pub fn http_get(addr: SocketAddr, path: &str, timeout: Duration) -> std::io::Result<String> {
    let mut s = TcpStream::connect_timeout(&addr, timeout)?;
    s.set_read_timeout(Some(timeout))?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nhost: {addr}\r\nconnection: close\r\n\r\n"
    )?;
    let mut body = String::new();
    s.read_to_string(&mut body)?;
    Ok(body)
}

/// The samples of a page, `name{labels}` → value, with `strip` taken off the names that
/// start with it (comments, headers and lines that are no sample are skipped).
pub fn parse(page: &str, strip: &str) -> HashMap<String, f64> {
    // A whole HTTP response: the page is what follows the headers.
    let body = match page.split_once("\r\n\r\n") {
        Some((_, body)) if page.starts_with("HTTP/") => body,
        _ => page,
    };
    let mut m = HashMap::new();
    for line in body.lines().filter(|l| !l.starts_with('#')) {
        if let Some((k, v)) = line.rsplit_once(' ')
            && let Ok(v) = v.parse::<f64>()
        {
            m.insert(k.strip_prefix(strip).unwrap_or(k).to_string(), v);
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_read_and_the_prefix_dropped() {
        let page = "HTTP/1.1 200 OK\r\ncontent-length: 9\r\n\r\n# HELP fairgne_learner_t_env x\n\
                    # TYPE fairgne_learner_t_env counter\nfairgne_learner_t_env 12\n\
                    fairgne_learner_eval{stat=\"jfi\"} 0.5\nfairgne_dual_lambda 1.5\n";
        let m = parse(page, "fairgne_learner_");
        assert_eq!(m["t_env"], 12.0);
        assert_eq!(m["eval{stat=\"jfi\"}"], 0.5);
        assert_eq!(m["fairgne_dual_lambda"], 1.5);
        assert_eq!(m.len(), 3);
    }
}
