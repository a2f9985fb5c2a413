//! `pdcmatch serve`: runs the HTTP service (see `pdcmatch::server`).

use pdcmatch::server::{ServeArgs, serve};

/// Starts a multi-threaded runtime for the async side; CPU work runs on the server's own
/// worker pool, so two runtime threads are plenty.
pub fn run(args: &ServeArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("pdcmatch-http")
        .build()?;
    rt.block_on(serve(args))
}
