//! `blend_shapes` gives the same bits wherever its buffers lie: the same parameters posed
//! in two processes (the CLI and a library call) must write the same mesh.

use facefit_model::forward::blend_shapes;
use faer::MatRef;
use proptest::prelude::*;

/// `template[r] + Σ_k c_k · basis[r, k]`, summed in order of `k`.
fn reference(template: &[f64], basis: &[f64], coeffs: &[f64]) -> Vec<f64> {
    let n = template.len();
    (0..n)
        .map(|r| {
            let mut x = template[r];
            for (k, &c) in coeffs.iter().enumerate() {
                x += c * basis[k * n + r];
            }
            x
        })
        .collect()
}

/// A `[rows]` template, a `[rows, cols]` basis (column-major) and `[cols]` coefficients.
fn problem() -> impl Strategy<Value = (Vec<f64>, Vec<f64>, Vec<f64>)> {
    (1usize..700, 1usize..40).prop_flat_map(|(rows, cols)| {
        (
            prop::collection::vec(-10.0f64..10.0, rows),
            prop::collection::vec(-1.0f64..1.0, rows * cols),
            prop::collection::vec(-3.0f64..3.0, cols),
        )
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn the_same_bits_at_any_address((template, basis, coeffs) in problem(), offset in 1usize..8) {
        let (rows, cols) = (template.len(), coeffs.len());
        let want = reference(&template, &basis, &coeffs);

        // The basis and the output at element offsets 0 and `offset` of their buffers.
        let mut shifted = vec![0.0; offset];
        shifted.extend_from_slice(&basis);
        let mut out_buf = vec![0.0; rows + offset];
        for (b, o) in [(0, 0), (offset, offset), (offset, 0), (0, offset)] {
            let src = if b == 0 { &basis[..] } else { &shifted[b..] };
            let m = MatRef::from_column_major_slice(src, rows, cols);
            let out = &mut out_buf[o..o + rows];
            out.fill(f64::NAN);
            blend_shapes(&template, m, &coeffs, out);
            for r in 0..rows {
                prop_assert_eq!(out[r].to_bits(), want[r].to_bits(), "row {} (offsets {}, {})", r, b, o);
            }
        }
    }
}
