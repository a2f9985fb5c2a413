//! Fuzz format detection + every reader, and check that any valid mesh survives an exact
//! OFF round trip (same vertex order, bit-identical positions, same faces).
#![no_main]
use libfuzzer_sys::fuzz_target;
use pdcmatch::mesh::{ReadLimits, off, read_mesh, validate, write};

fuzz_target!(|data: &[u8]| {
    let limits = ReadLimits {
        max_vertices: 100_000,
        max_faces: 200_000,
        max_bytes: 1 << 20,
    };
    let Ok((mesh, info)) = read_mesh(data, None, &limits) else {
        return;
    };
    let Ok((mesh, _report)) = validate(mesh, &info) else {
        return;
    };
    let bytes = write::write_off(&mesh);
    let big = ReadLimits::default();
    match off::read_off(&bytes, &big) {
        Ok((back, _)) => {
            assert_eq!(back.faces, mesh.faces);
            assert_eq!(back.positions.len(), mesh.positions.len());
            for (a, b) in back.positions.iter().zip(&mesh.positions) {
                assert_eq!(a.map(f64::to_bits), b.map(f64::to_bits));
            }
        }
        Err(e) => panic!("OFF round trip of a valid mesh failed: {e}"),
    }
});
