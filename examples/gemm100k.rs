use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
fn main() {
    let n = 100_000;
    let j = 300;
    let b = 8;
    let v = Mat::<f64>::from_fn(n, j, |i, c| ((i * 7 + c * 13) % 17) as f64);
    let w = Mat::<f64>::from_fn(n, b, |i, c| ((i * 3 + c * 5) % 11) as f64);
    let mut ht = Mat::<f64>::zeros(b, j);
    let mut h = Mat::<f64>::zeros(j, b);
    let mut w2 = w.clone();
    let reps = 5;
    let bytes = (n * j * 8 * reps) as f64;
    for par in [Par::Seq, Par::rayon(2)] {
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
        let a = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        for _ in 0..reps {
            matmul(w2.as_mut(), Accum::Add, v.as_ref(), h.as_ref(), -1.0, par);
        }
        let c = t.elapsed().as_secs_f64();
        // hand-rolled row-chunked W^T V
        let t = std::time::Instant::now();
        for _ in 0..reps {
            let mut acc = vec![0.0f64; b * j];
            for col in 0..j {
                let vc = v.col(col).try_as_col_major().unwrap().as_slice();
                for q in 0..b {
                    let wq = w.col(q).try_as_col_major().unwrap().as_slice();
                    let mut s = [0.0f64; 4];
                    let chunks = n / 4;
                    for i in 0..chunks {
                        for l in 0..4 {
                            s[l] += vc[4 * i + l] * wq[4 * i + l];
                        }
                    }
                    acc[col * b + q] = s.iter().sum();
                }
            }
            std::hint::black_box(&acc);
        }
        let d = t.elapsed().as_secs_f64();
        println!(
            "{:?}: WtV {:.2} GB/s ({:.0} ms), W-=Vh {:.2} GB/s ({:.0} ms), naive WtV {:.2} GB/s",
            par,
            bytes / a / 1e9,
            a * 1e3 / reps as f64,
            bytes / c / 1e9,
            c * 1e3 / reps as f64,
            bytes / d / 1e9
        );
    }
}
