//! Fuzz the stl reader, then validation and normalization of whatever it accepts.
#![no_main]
use libfuzzer_sys::fuzz_target;
use pdcmatch::mesh::{ReadLimits, normalize, validate};

fuzz_target!(|data: &[u8]| {
    // Small limits keep each run fast; the readers must still never panic or over-allocate.
    let limits = ReadLimits {
        max_vertices: 100_000,
        max_faces: 200_000,
        max_bytes: 1 << 20,
    };
    if let Ok((mesh, info)) = pdcmatch::mesh::stl::read_stl(data, &limits)
        && let Ok((mesh, _report)) = validate(mesh, &info)
    {
        let _ = normalize(&mesh);
    }
});
