use pdcmatch::spectral::eigen::*;
use pdcmatch::spectral::laplacian::*;
use pdcmatch::*;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let b_sz: usize = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(8);
    let m_sz: Option<usize> = args.get(2).map(|s| s.parse().unwrap());
    let threads: usize = args.get(3).map(|s| s.parse().unwrap()).unwrap_or(1);
    let txt = std::fs::read_to_string("../shared/data/FAUST_r/off/tr_reg_080.off").unwrap();
    let mut it = txt.split_whitespace();
    it.next();
    let nv: usize = it.next().unwrap().parse().unwrap();
    let nf: usize = it.next().unwrap().parse().unwrap();
    it.next();
    let pos: Vec<[f64; 3]> = (0..nv)
        .map(|_| [0, 0, 0].map(|_: i32| it.next().unwrap().parse::<f64>().unwrap()))
        .collect();
    let faces: Vec<[u32; 3]> = (0..nf)
        .map(|_| {
            it.next();
            [0, 0, 0].map(|_: i32| it.next().unwrap().parse::<u32>().unwrap())
        })
        .collect();
    let mesh = TriMesh::new(pos, faces);
    let area: f64 = face_areas(&mesh).iter().sum();
    let mesh = shapes::scaled(&mesh, 1.0 / area.sqrt());
    let l = cotan_laplacian(&mesh).unwrap();
    let m = lumped_mass(&mesh);
    let p = EigenParams {
        k: 200,
        block_size: b_sz,
        basis_size: m_sz,
        threads,
        ..Default::default()
    };
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let b = eigenbasis(&l, &m, &p, &CancelFlag::new()).unwrap();
        println!(
            "{:?} {:?} maxres {:.2e} ev1 {} ev199 {}",
            t.elapsed(),
            b.stats,
            b.max_residual(),
            b.evals[1],
            b.evals[199]
        );
    }
}
