//! Weight initialisation: orthogonal matrices as `torch.nn.init.orthogonal_` makes them
//! (Saxe et al. 2014), the initialisation CleanRL's `layer_init` uses with gains √2 for hidden
//! layers, 0.01 for the policy output and 1 for the value output.

use rand::Rng;
use rand_distr::StandardNormal;

/// A `rows × cols` row-major matrix with orthonormal rows or columns (whichever are fewer),
/// scaled by `gain`.
///
/// As in torch: draw a Gaussian matrix, take the Q of its QR decomposition with the signs of
/// R's diagonal folded in (so the distribution is uniform over orthogonal matrices), and
/// transpose when there are fewer rows than columns. Modified Gram–Schmidt yields exactly that
/// sign-corrected Q, since it makes R's diagonal positive.
pub fn orthogonal<R: Rng + ?Sized>(rng: &mut R, rows: usize, cols: usize, gain: f64) -> Vec<f32> {
    // Work on a tall m × n matrix (m ≥ n), column by column.
    let (m, n) = if rows >= cols { (rows, cols) } else { (cols, rows) };
    let mut a: Vec<Vec<f64>> =
        (0..n).map(|_| (0..m).map(|_| rng.sample::<f64, _>(StandardNormal)).collect()).collect();
    for j in 0..n {
        let (done, rest) = a.split_at_mut(j);
        let col = &mut rest[0];
        for q in done.iter() {
            let dot: f64 = q.iter().zip(col.iter()).map(|(x, y)| x * y).sum();
            col.iter_mut().zip(q).for_each(|(c, qv)| *c -= dot * qv);
        }
        let norm = col.iter().map(|x| x * x).sum::<f64>().sqrt().max(f64::MIN_POSITIVE);
        col.iter_mut().for_each(|c| *c /= norm);
    }
    let mut out = vec![0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            // Tall case: element (r, c) is column c of Q, row r; wide case: the transpose.
            let v = if rows >= cols { a[c][r] } else { a[r][c] };
            out[r * cols + c] = (gain * v) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn gram(w: &[f32], rows: usize, cols: usize, by_rows: bool) -> Vec<f64> {
        let k = if by_rows { rows } else { cols };
        let at = |i: usize, l: usize| if by_rows { w[i * cols + l] } else { w[l * cols + i] } as f64;
        let len = if by_rows { cols } else { rows };
        let mut g = vec![0.0; k * k];
        for i in 0..k {
            for j in 0..k {
                g[i * k + j] = (0..len).map(|l| at(i, l) * at(j, l)).sum();
            }
        }
        g
    }

    #[test]
    fn orthonormal_columns_or_rows_times_gain() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(7);
        for &(rows, cols) in &[(64, 4), (4, 64), (64, 64), (2, 64), (1, 64)] {
            let gain = 2f64.sqrt();
            let w = orthogonal(&mut rng, rows, cols, gain);
            let by_rows = rows < cols;
            let k = rows.min(cols);
            let g = gram(&w, rows, cols, by_rows);
            for i in 0..k {
                for j in 0..k {
                    let want = if i == j { gain * gain } else { 0.0 };
                    assert!((g[i * k + j] - want).abs() < 1e-5, "{rows}x{cols} gram[{i},{j}]");
                }
            }
        }
    }
}
