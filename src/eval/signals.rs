//! The per-landmark confidence signals of an evaluation, as CSV: the data the calibrated
//! confidence's weights are fitted on ([`crate::pdc::confidence`], `scripts/fit_confidence.py`).
//!
//! One line per scored landmark on the source's main part:
//! `source,target,landmark,error,<SIGNAL_NAMES...>`, the error in normalized (unit-area) units.

use super::EvalError;
use crate::pdc::confidence::{SIGNAL_NAMES, VertexSignals};
use crate::prepare::PreparedShape;

fn io(e: std::io::Error) -> EvalError {
    EvalError::InvalidInput(format!("writing the confidence signals: {e}"))
}

/// The CSV header line.
pub fn write_header(out: &mut dyn std::io::Write) -> Result<(), EvalError> {
    writeln!(
        out,
        "source,target,landmark,error,{}",
        SIGNAL_NAMES.join(",")
    )
    .map_err(io)
}

/// One line per landmark `l` whose source vertex `corr_source[l]` is on the main part of
/// `src_shape` (`signals: [n_main][N_SIGNALS]`, `errors: [n_landmarks]`).
pub fn write_rows(
    out: &mut dyn std::io::Write,
    source: &str,
    target: &str,
    src_shape: &PreparedShape,
    corr_source: &[u32],
    errors: &[f64],
    signals: &VertexSignals,
) -> Result<(), EvalError> {
    for (l, (&s, &e)) in corr_source.iter().zip(errors).enumerate() {
        let Some(row) = src_shape
            .main_from_input(s as usize)
            .and_then(|m| signals.rows.get(m))
        else {
            continue;
        };
        let values: Vec<String> = row.iter().map(|v| format!("{v:.6}")).collect();
        writeln!(out, "{source},{target},{l},{e:.6},{}", values.join(",")).map_err(io)?;
    }
    Ok(())
}
