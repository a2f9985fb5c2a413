//! Readiness: the self-test a replica runs before it takes traffic, and the start of its
//! shared-queue consumer once it passed (here, above both the state and the consumer, so that
//! neither imports the other).

use super::consumer;
use super::error::AppError;
use super::input::{MatchOptions, MeshInput};
use super::state::AppState;
use super::work::{MatchWork, Side, run_match};
use crate::cancel::CancelFlag;
use crate::mesh::TriMesh;
use crate::shapes;

impl AppState {
    /// Runs the configured matcher on a built-in pair (a bent torus against itself, bent
    /// further) through the whole worker path, and marks the server ready when the result is
    /// well formed. (Accuracy is measured by `pdcmatch eval`; here only the
    /// shape of the result is checked.)
    pub async fn self_test(&self) -> Result<(), AppError> {
        let base = shapes::torus(24, 12, 1.0, 0.4);
        let inline = |m: TriMesh| Side::Input(MeshInput::Inline(m));
        let work = MatchWork {
            source: inline(shapes::bend(&base, 0.3)),
            target: inline(shapes::bend(&base, 0.6)),
            options: MatchOptions::default(),
            k: self.config.k.min(30.max(self.matcher.min_eigenpairs())),
        };
        let state = self.clone();
        let deadline = tokio::time::Instant::now() + self.config.deadline;
        let res = self
            .pool
            .run(CancelFlag::new(), deadline, move |c| {
                run_match(&state, &work, c, &|_, _| {})
            })
            .await?;
        if res.n_source != 288 || res.target_from_source.as_ref().map(Vec::len) != Some(288) {
            return Err(AppError::internal(
                "self-test produced a wrong-sized result",
            ));
        }
        if let Some(queue) = self.mark_ready() {
            tokio::spawn(consumer::run(self.clone(), queue));
        }
        tracing::info!(method = %res.method, ms = res.timings_ms.get("total"), "self-test passed; ready");
        Ok(())
    }
}
