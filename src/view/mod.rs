//! `nvs view RUN|FILE.ply`: the splats in the browser. A small HTTP server (tiny_http) answers the page,
//! its vendored renderer (Spark on three.js) and the run's files ([`routes`]); the page follows the
//! training when point_cloud.ply is rewritten. `nvs train --view` runs the same server beside training.

pub mod routes;

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Result, anyhow, bail};

use crate::run::folder::RunFolder;
pub use routes::{Reply, Site};

pub const DEFAULT_PORT: u16 = 7007;

/// The address options shared by `nvs view` and `nvs train --view`.
#[derive(Clone, Debug, clap::Args)]
pub struct ViewAddress {
    /// Port to serve on (0: any free one; the address is printed).
    #[arg(long, default_value_t = DEFAULT_PORT)]
    pub port: u16,
    /// Address to listen on. The default serves this machine only; another address (0.0.0.0: every
    /// network) lets anyone who reaches it see the run's model, cameras and images.
    #[arg(long, default_value_t = IpAddr::V4(Ipv4Addr::LOCALHOST))]
    pub host: IpAddr,
}

#[derive(Clone, Debug, clap::Args)]
pub struct ViewRequest {
    /// A run folder (its point_cloud.ply, cameras.json, metrics.json and the scene's images), or a
    /// 3DGS .ply file.
    pub target: PathBuf,
    #[command(flatten)]
    pub address: ViewAddress,
}

/// A running server; it stops when dropped.
pub struct ViewServer {
    pub address: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ViewServer {
    pub fn url(&self) -> String {
        let host = match self.address.ip() {
            IpAddr::V6(ip) => format!("[{ip}]"),
            IpAddr::V4(ip) => ip.to_string(),
        };
        format!("http://{host}:{}/", self.address.port())
    }
}

impl Drop for ViewServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// What `target` is: a run folder, or a PLY file.
pub fn site(target: &std::path::Path) -> Result<Site> {
    if target.is_dir() {
        let run = RunFolder::new(target);
        if !run.config().is_file() && !run.point_cloud().is_file() {
            bail!(
                "{} is not a run folder: it has neither config.json nor point_cloud.ply",
                target.display()
            );
        }
        Ok(Site::Run(run))
    } else if target.is_file() {
        let is_ply = target.extension().is_some_and(|e| e.eq_ignore_ascii_case("ply"));
        if !is_ply {
            bail!("{} is neither a run folder nor a .ply file", target.display());
        }
        crate::io::ply::read_gaussians(target)?;
        Ok(Site::Ply(target.to_path_buf()))
    } else {
        bail!("{} does not exist", target.display())
    }
}

/// Binds `address` and serves `site` from a thread of its own.
pub fn start(site: Site, address: &ViewAddress) -> Result<ViewServer> {
    let bind = SocketAddr::new(address.host, address.port);
    let server = tiny_http::Server::http(bind).map_err(|e| {
        anyhow!(
            "cannot serve on {bind}: {e}{}",
            if address.port != 0 {
                "; choose another --port (0: any free one)"
            } else {
                ""
            }
        )
    })?;
    let bound = server
        .server_addr()
        .to_ip()
        .ok_or_else(|| anyhow!("the server is not on an IP address"))?;
    let stop = Arc::new(AtomicBool::new(false));
    let thread = {
        let stop = stop.clone();
        let site = Arc::new(site);
        std::thread::spawn(move || {
            while !stop.load(Ordering::SeqCst) {
                match server.recv_timeout(Duration::from_millis(200)) {
                    Ok(Some(request)) => {
                        let site = site.clone();
                        std::thread::spawn(move || answer(&site, request, bound));
                    }
                    Ok(None) => {}
                    Err(_) => break,
                }
            }
        })
    };
    Ok(ViewServer {
        address: bound,
        stop,
        thread: Some(thread),
    })
}

/// `nvs view`: serves until Ctrl-C or SIGTERM.
pub fn view(request: &ViewRequest) -> Result<()> {
    let site = site(&request.target)?;
    let interrupt = crate::io::interrupt::InterruptFlag::install()?;
    let server = start(site, &request.address)?;
    crate::errln!(
        "viewing {} at {} (Ctrl-C to stop)",
        request.target.display(),
        server.url()
    );
    interrupt.wait();
    drop(server);
    crate::errln!("stopped");
    Ok(())
}

/// Whether a request's Host header names the server itself. A page elsewhere can point a domain of its
/// own at 127.0.0.1 (DNS rebinding); its requests then carry that domain, and are refused.
fn host_allowed(host: Option<&str>, bound: SocketAddr) -> bool {
    if !bound.ip().is_loopback() {
        return true;
    }
    let Some(host) = host else { return false };
    let name = match host.rsplit_once(':') {
        Some((name, port)) if !name.is_empty() && !name.ends_with(':') => {
            if port.parse::<u16>().ok() != Some(bound.port()) {
                return false;
            }
            name
        }
        _ => host,
    };
    matches!(name, "127.0.0.1" | "localhost" | "[::1]")
}

fn answer(site: &Site, request: tiny_http::Request, bound: SocketAddr) {
    use tiny_http::{Header, Method, Response};
    let header = |name: &str, value: &str| Header::from_bytes(name.as_bytes(), value.as_bytes()).ok();
    let host = request
        .headers()
        .iter()
        .find(|h| h.field.equiv("Host"))
        .map(|h| h.value.as_str().to_string());
    if !host_allowed(host.as_deref(), bound) {
        let _ = request.respond(Response::from_string("forbidden host").with_status_code(403));
        return;
    }
    if !matches!(request.method(), Method::Get | Method::Head) {
        let _ = request.respond(Response::from_string("method not allowed").with_status_code(405));
        return;
    }
    let no_store = header("Cache-Control", "no-store");
    let result = match site.reply(request.url()) {
        Reply::Asset { content_type, bytes } => {
            let mut response = Response::from_data(bytes);
            response.add_header(header("Content-Type", content_type).unwrap());
            request.respond(response)
        }
        Reply::Json(value) => {
            let mut response = Response::from_string(value.to_string());
            response.add_header(header("Content-Type", "application/json").unwrap());
            response.add_header(no_store.unwrap());
            request.respond(response)
        }
        Reply::File { content_type, path } => match std::fs::File::open(&path) {
            Ok(file) => {
                let mut response = Response::from_file(file);
                response.add_header(header("Content-Type", content_type).unwrap());
                response.add_header(no_store.unwrap());
                request.respond(response)
            }
            Err(_) => request.respond(Response::from_string("not found").with_status_code(404)),
        },
        Reply::NotFound => request.respond(Response::from_string("not found").with_status_code(404)),
    };
    // A browser that goes away mid-answer is not an error of the server's.
    drop(result);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_servers_own_host_names_are_answered_on_loopback() {
        let bound: SocketAddr = "127.0.0.1:7007".parse().unwrap();
        for host in ["127.0.0.1:7007", "localhost:7007", "[::1]:7007", "localhost"] {
            assert!(host_allowed(Some(host), bound), "{host}");
        }
        for host in [
            "evil.example:7007",
            "127.0.0.1:80",
            "127.0.0.1.evil.example:7007",
            "",
        ] {
            assert!(!host_allowed(Some(host), bound), "{host}");
        }
        assert!(!host_allowed(None, bound));
        let everywhere: SocketAddr = "0.0.0.0:7007".parse().unwrap();
        assert!(host_allowed(Some("192.168.1.5:7007"), everywhere));
    }
}
