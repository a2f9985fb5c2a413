use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
fn main() {
    let n = 5000;
    let j = 300;
    for b in [8usize, 16, 32] {
        let v = Mat::<f64>::from_fn(n, j, |i, c| ((i * 7 + c * 13) % 17) as f64);
        let w = Mat::<f64>::from_fn(n, b, |i, c| ((i * 3 + c * 5) % 11) as f64);
        let mut h = Mat::<f64>::zeros(j, b);
        let mut ht = Mat::<f64>::zeros(b, j);
        let mut w2 = w.clone();
        let reps = 50;
        let flops = 2.0 * n as f64 * j as f64 * b as f64 * reps as f64;
        for par in [Par::Seq, Par::rayon(2)] {
            let t = std::time::Instant::now();
            for _ in 0..reps {
                matmul(
                    h.as_mut(),
                    Accum::Replace,
                    v.transpose(),
                    w.as_ref(),
                    1.0,
                    par,
                );
            }
            let a = t.elapsed().as_secs_f64();
            let t = std::time::Instant::now();
            for _ in 0..reps {
                matmul(
                    ht.as_mut(),
                    Accum::Replace,
                    w.transpose(),
                    v.as_ref(),
                    1.0,
                    par,
                );
            }
            let bb = t.elapsed().as_secs_f64();
            let t = std::time::Instant::now();
            for _ in 0..reps {
                matmul(w2.as_mut(), Accum::Add, v.as_ref(), h.as_ref(), -1.0, par);
            }
            let c = t.elapsed().as_secs_f64();
            let mut wt = w.transpose().to_owned();
            let t = std::time::Instant::now();
            for _ in 0..reps {
                matmul(
                    wt.as_mut(),
                    Accum::Add,
                    ht.as_ref(),
                    v.transpose(),
                    -1.0,
                    par,
                );
            }
            let d = t.elapsed().as_secs_f64();
            println!("  Wt-=htVt {:.1} GF/s", flops / d / 1e9);
            println!(
                "b={b} {:?}: VtW {:.1} GF/s, WtV {:.1} GF/s, W-=Vh {:.1} GF/s",
                par,
                flops / a / 1e9,
                flops / bb / 1e9,
                flops / c / 1e9
            );
        }
    }
}
