//! Malformed inputs from `tests/corpus/malformed/`: each must give its typed error, never panic,
//! and never make a reader allocate much (a counting allocator records the largest request).
use pdcmatch::mesh::{MeshError, ReadLimits, read_mesh, validate};
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Records the largest single allocation; the corpus files are tiny, so anything big means a
/// reader trusted a header count.
struct Counting;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: forwarding the caller's layout unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by `System` with this layout (see `alloc`).
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        // SAFETY: as for `alloc`/`dealloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// No corpus file may cause a single allocation above this.
const MAX_ALLOC: usize = 4 << 20;

fn corpus(name: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/corpus/malformed")
        .join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Reads a corpus file (with its own name as the hint) and validates it when it parses.
fn outcome(name: &str) -> Result<(), MeshError> {
    let bytes = corpus(name);
    let (mesh, info) = read_mesh(&bytes, Some(name), &ReadLimits::default())?;
    validate(mesh, &info).map(|_| ())
}

macro_rules! expect {
    ($name:literal, $pat:pat) => {{
        let got = outcome($name);
        assert!(
            matches!(got, Err($pat)),
            "{}: expected {}, got {:?}",
            $name,
            stringify!($pat),
            got
        );
    }};
}

#[test]
fn off_malformed() {
    expect!("truncated.off", MeshError::Truncated { .. });
    expect!("truncated_faces.off", MeshError::Truncated { .. });
    expect!(
        "absurd_counts.off",
        MeshError::LimitExceeded {
            what: "vertices",
            ..
        }
    );
    expect!("absurd_counts_fit.off", MeshError::Truncated { .. });
    expect!("nan.off", MeshError::NonFinite { vertex: 1 });
    expect!(
        "out_of_range.off",
        MeshError::IndexOutOfRange {
            face: 0,
            index: 5,
            n_vertices: 3
        }
    );
    expect!("two_corner_face.off", MeshError::Parse { .. });
    expect!("bad_number.off", MeshError::Parse { .. });
    expect!("empty.off", MeshError::UnsupportedFormat(_));
}

#[test]
fn obj_malformed() {
    expect!(
        "out_of_range.obj",
        MeshError::IndexOutOfRange {
            face: 0,
            index: 9,
            ..
        }
    );
    expect!(
        "negative_out_of_range.obj",
        MeshError::IndexOutOfRange {
            face: 0,
            index: -4,
            ..
        }
    );
    expect!("bad_number.obj", MeshError::Parse { .. });
}

#[test]
fn ply_malformed() {
    expect!("truncated_ascii.ply", MeshError::Truncated { .. });
    expect!("truncated_binary.ply", MeshError::Truncated { .. });
    expect!(
        "absurd_counts.ply",
        MeshError::LimitExceeded {
            what: "vertices",
            ..
        }
    );
    expect!("absurd_counts_fit.ply", MeshError::Truncated { .. });
    expect!("absurd_list.ply", MeshError::Truncated { .. });
    expect!("unknown_type.ply", MeshError::Parse { .. });
    expect!("no_end_header.ply", MeshError::Truncated { .. });
    expect!(
        "out_of_range.ply",
        MeshError::IndexOutOfRange { index: 3, .. }
    );
}

#[test]
fn stl_malformed() {
    expect!("truncated.stl", MeshError::Truncated { .. });
    expect!(
        "absurd_counts.stl",
        MeshError::LimitExceeded { what: "faces", .. }
    );
    expect!("truncated_ascii.stl", MeshError::Truncated { .. });
    expect!("short_header.stl", MeshError::Truncated { .. });
}

#[test]
fn gltf_malformed() {
    expect!("truncated.glb", MeshError::Truncated { .. });
    expect!("truncated_chunk.glb", MeshError::Truncated { .. });
    expect!("tiny.glb", MeshError::Truncated { .. });
    expect!("broken_accessor_offset.gltf", MeshError::OutOfBounds { .. });
    expect!("broken_accessor_count.gltf", MeshError::OutOfBounds { .. });
    expect!("broken_view.gltf", MeshError::OutOfBounds { .. });
    expect!("short_buffer.gltf", MeshError::OutOfBounds { .. });
    expect!("index_out_of_range.gltf", MeshError::OutOfBounds { .. });
    expect!("external_uri.gltf", MeshError::ExternalUri { .. });
    expect!("bad_base64.gltf", MeshError::Gltf(_));
    expect!("bad_json.gltf", MeshError::Gltf(_));
    expect!("cyclic_nodes.gltf", MeshError::Gltf(_));
    // Found by fuzzing: a dangling POSITION accessor index panicked inside gltf-json's validation.
    expect!("fuzz_dangling_position_1.glb", MeshError::Gltf(_));
    expect!("fuzz_dangling_position_2.glb", MeshError::Gltf(_));
}

#[test]
fn garbage_is_unsupported() {
    expect!("random.bin", MeshError::UnsupportedFormat(_));
    expect!("garbage.bin", MeshError::UnsupportedFormat(_));
    // The error names what was seen.
    let Err(MeshError::UnsupportedFormat(msg)) = outcome("random.bin") else {
        panic!("random.bin must be unsupported");
    };
    assert!(msg.contains("1024 bytes"), "{msg}");
}

/// Every corpus file under every reader (not just the detected one) errors or parses, without
/// panicking and without a large allocation.
#[test]
fn every_reader_survives_every_file() {
    use pdcmatch::mesh::{gltf, obj, off, ply, stl};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/corpus/malformed");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("corpus dir") {
        let bytes = std::fs::read(entry.expect("entry").path()).expect("read");
        let limits = ReadLimits::default();
        let _ = off::read_off(&bytes, &limits);
        let _ = obj::read_obj(&bytes, &limits);
        let _ = ply::read_ply(&bytes, &limits);
        let _ = stl::read_stl(&bytes, &limits);
        let _ = gltf::read_gltf(&bytes, &limits);
        let _ = read_mesh(&bytes, None, &limits);
        n += 1;
    }
    assert!(n >= 30, "corpus has only {n} files");
    let largest = LARGEST.load(Ordering::Relaxed);
    assert!(largest < MAX_ALLOC, "largest allocation {largest} bytes");
}

#[test]
fn byte_limit_is_enforced() {
    let limits = ReadLimits {
        max_bytes: 10,
        ..ReadLimits::default()
    };
    let got = read_mesh(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", None, &limits);
    assert!(
        matches!(
            got,
            Err(MeshError::LimitExceeded {
                what: "input bytes",
                limit: 10,
                ..
            })
        ),
        "{got:?}"
    );
}
