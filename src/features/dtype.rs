//! The f32 / f64 dispatch of the custom candle ops (one macro, used by every op file).

/// Runs `$body` with the type `$T` bound to the element type of `$dtype` (`f32` or `f64`): the one
/// dtype dispatch of every custom op, for forwards on storages (`storage.dtype()`) and backwards
/// on tensors (`tensor.dtype()`). Any other dtype is an error naming `$op`.
macro_rules! for_real_dtype {
    ($dtype:expr, $op:expr, |$T:ident| $body:expr) => {
        match $dtype {
            candle_core::DType::F32 => {
                type $T = f32;
                $body
            }
            candle_core::DType::F64 => {
                type $T = f64;
                $body
            }
            d => candle_core::bail!("{}: only f32 and f64 tensors are supported, got {d:?}", $op),
        }
    };
}
pub(crate) use for_real_dtype;
