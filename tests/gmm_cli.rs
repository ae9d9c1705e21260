//! `facefit gmm` end to end: reads .npy and per-scan JSON coefficients, recovers a
//! two-component mixture by BIC, rejects ragged, non-finite or truncated input naming the
//! file, and refuses priors with components too thin to sample from.

use std::process::Command;

fn facefit(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_facefit"))
        .args(args)
        .output()
        .unwrap()
}

/// Writes `values` as a C-ordered [rows, len / rows] .npy array of `T`.
fn write_npy<T: npyz::AutoSerialize>(path: &std::path::Path, rows: u64, values: Vec<T>) {
    use npyz::WriterBuilder;
    let cols = values.len() as u64 / rows;
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[rows, cols])
        .writer(std::io::BufWriter::new(
            std::fs::File::create(path).unwrap(),
        ))
        .begin_nd()
        .unwrap();
    w.extend(values).unwrap();
    w.finish().unwrap();
}

/// Two well-separated Gaussian clusters in 3 dimensions (weights 1/4, 3/4), drawn with a
/// fixed linear congruential generator and Box-Muller so the test needs no RNG crate.
fn data() -> Vec<[f64; 3]> {
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    let mut uniform = move || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let mut normal =
        move || (-2.0 * uniform().ln()).sqrt() * (std::f64::consts::TAU * uniform()).cos();
    (0..400)
        .map(|i| {
            let c = if i % 4 == 0 { 6.0 } else { 0.0 };
            [c + normal(), c + normal(), normal()]
        })
        .collect()
}

#[test]
fn bic_finds_two_components_from_npy_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let npy = dir.path().join("alpha.npy");
    write_npy(&npy, 400, data().iter().flatten().copied().collect());
    let out = dir.path().join("prior.json");
    let o = facefit(&[
        "gmm",
        "--coeffs",
        npy.to_str().unwrap(),
        "--components",
        "auto",
        "--max-components",
        "4",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let prior: facefit_sampler::IdentityPrior =
        facefit_sampler::IdentityPrior::from_json_file(&out).unwrap();
    assert_eq!(prior.components.len(), 2);
    let mut w: Vec<f64> = prior.components.iter().map(|c| c.weight).collect();
    w.sort_by(f64::total_cmp);
    assert!(
        (w[0] - 0.25).abs() < 0.02 && (w[1] - 0.75).abs() < 0.02,
        "weights {w:?}"
    );

    let json = dir.path().join("params.json");
    let scans: Vec<serde_json::Value> = data()
        .iter()
        .map(|r| serde_json::json!({"file": "scan.ply", "params": {"identity": r}}))
        .collect();
    std::fs::write(&json, serde_json::json!({ "scans": scans }).to_string()).unwrap();
    let o = facefit(&[
        "gmm",
        "--coeffs",
        json.to_str().unwrap(),
        "--components",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn ragged_or_nan_coefficients_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("prior.json");
    for (body, expect) in [
        (
            r#"{"scans": [{"identity": [1, 2]}, {"identity": [1]}]}"#,
            "row 1 has 1",
        ),
        (
            r#"[[1, 2], [1, "x"]]"#,
            "[1][1]: a string, expected a number",
        ),
        (r#"[]"#, "an empty array, expected one entry per scan"),
    ] {
        let p = dir.path().join("bad.json");
        std::fs::write(&p, body).unwrap();
        let o = facefit(&[
            "gmm",
            "--coeffs",
            p.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("bad.json") && err.contains(expect),
            "{err}"
        );
        assert!(!out.exists());
    }

    // Five samples in three dimensions cannot hold two full covariances.
    let p = dir.path().join("few.json");
    std::fs::write(&p, "[[0,0,1],[1,0,0],[0,1,0],[1,1,1],[2,0,1]]").unwrap();
    let o = facefit(&[
        "gmm",
        "--coeffs",
        p.to_str().unwrap(),
        "--components",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("few.json") && err.contains("--covariance diag"),
        "{err}"
    );

    // One sample: too few for any fit, said as of the file.
    let p1 = dir.path().join("one.json");
    std::fs::write(&p1, "[[0.5, -1.0, 2.0]]").unwrap();
    let o = facefit(&[
        "gmm",
        "--coeffs",
        p1.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("one.json: 1 sample(s) in 3 dimensions")
            && err.contains("needs at least 4")
            && !err.contains("<in memory>"),
        "{err}"
    );
    assert!(!out.exists());

    // Settings EM cannot run with: each refused naming its flag, nothing written.
    for bad in [
        ["--components", "0"],
        ["--max-components", "0"],
        ["--n-init", "0"],
        ["--max-iter", "0"],
        ["--sigma", "0"],
        ["--sigma", "nan"],
        ["--reg-covar", "-1e-6"],
        ["--tol", "inf"],
    ] {
        let flag = format!("{}={}", bad[0], bad[1]);
        let mut args = vec!["gmm", "--coeffs", p.to_str().unwrap(), &flag];
        if bad[0] == "--max-components" {
            args.extend(["--components", "auto"]);
        }
        args.extend(["--out", out.to_str().unwrap()]);
        let o = facefit(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(bad[0]), "{flag}: {err}");
        assert!(!err.contains("<in memory>"), "{flag}: {err}");
        assert!(!out.exists());
    }
}

/// Files that hold no coefficient rows in the shapes read (another command's output, an
/// object without `scans`, a params.json of another version, entries without identity,
/// rows of no coefficients) are refused saying what was found and what was expected,
/// not as "no coefficient rows".
#[test]
fn misshapen_coefficient_files_say_what_was_expected() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("prior.json");
    let p = dir.path().join("bad.json");
    for (body, expect) in [
        ("42", "bad.json: a number, expected [[...], ...]"),
        (
            r#"{"scan": [[1, 2]]}"#,
            r#"bad.json: an object without "scans", expected [[...], ...]"#,
        ),
        (
            r#"{"format": "facefit-train-report", "scans": []}"#,
            r#"bad.json: format: "facefit-train-report", expected "facefit-scan-params""#,
        ),
        (
            r#"{"format": "facefit-scan-params", "version": 2, "scans": [{"identity": [1]}]}"#,
            "bad.json: version: 2, this reader reads version 1",
        ),
        (
            r#"{"scans": {}}"#,
            "bad.json: scans: an object, expected an array",
        ),
        (
            r#"{"scans": []}"#,
            "bad.json: scans: empty, expected one entry per scan",
        ),
        (
            r#"{"scans": [{"params": {"expression": {}}}]}"#,
            "bad.json: scans[0].params.identity: absent, expected an array of numbers",
        ),
        (
            "[[], [], []]",
            "bad.json: 3 rows of 0 coefficients, expected K ≥ 1",
        ),
    ] {
        std::fs::write(&p, body).unwrap();
        let o = facefit(&[
            "gmm",
            "--coeffs",
            p.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(expect), "{body}: {err}");
        assert!(!err.contains("no coefficient rows"), "{body}: {err}");
        assert!(!out.exists());
    }
    let npy = dir.path().join("alpha.npy");
    write_npy::<f64>(&npy, 5, vec![]);
    let o = facefit(&[
        "gmm",
        "--coeffs",
        npy.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("alpha.npy: shape [5, 0]: rows of 0 coefficients"),
        "{err}"
    );
}

/// `--out` is checked before the fit: a folder or a missing folder is refused naming the
/// flag, and the coefficients file itself (by any name, a hard link too) is never replaced
/// by the prior.
#[test]
fn out_is_checked_before_the_fit_and_never_replaces_the_coefficients() {
    let dir = tempfile::tempdir().unwrap();
    let coeffs = dir.path().join("params.json");
    let rows: Vec<Vec<f64>> = data().iter().map(|r| r.to_vec()).collect();
    std::fs::write(&coeffs, serde_json::to_string(&rows).unwrap()).unwrap();
    let before = std::fs::read(&coeffs).unwrap();
    let folder = dir.path().join("prior.json");
    std::fs::create_dir(&folder).unwrap();
    let missing = dir.path().join("no/prior.json");
    let same = dir.path().join(".").join("params.json");
    let linked = dir.path().join("linked.json");
    std::fs::hard_link(&coeffs, &linked).unwrap();
    // Another of the project's files (a scan folder's ground truth) is not replaced either.
    let truth = dir.path().join("truth.json");
    let truth_text = r#"{"format": "facefit-synth-truth", "version": 1}"#;
    std::fs::write(&truth, truth_text).unwrap();
    for (out, expect) in [
        (
            &folder,
            "--out: ".to_string() + folder.to_str().unwrap() + ": is a folder",
        ),
        (
            &missing,
            format!(
                "--out: {}: the folder {} does not exist",
                missing.display(),
                dir.path().join("no").display()
            ),
        ),
        (
            &same,
            format!("--out {}: is the --coeffs file", same.display()),
        ),
        (
            &linked,
            format!("--out {}: is the --coeffs file", linked.display()),
        ),
        (
            &truth,
            format!(
                "--out {}: holds a \"facefit-synth-truth\" file, which this command would replace",
                truth.display()
            ),
        ),
    ] {
        let o = facefit(&[
            "gmm",
            "--coeffs",
            coeffs.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(&expect), "{err}");
        // Refused before the fit, which would print its summary.
        assert!(
            o.stdout.is_empty(),
            "{}",
            String::from_utf8_lossy(&o.stdout)
        );
    }
    assert_eq!(std::fs::read(&coeffs).unwrap(), before);
    assert_eq!(std::fs::read_to_string(&truth).unwrap(), truth_text);
    assert!(!dir.path().join("no").exists());
}

/// Too few samples for the components asked for, at every C and for both shapes, and a fit
/// that ends with a component on one sample: each refused naming the file, the component
/// and what it needs, nothing written; `--components auto` lists such a C as rejected and
/// picks a healthy one.
#[test]
fn thin_components_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("prior.json");
    let run = |coeffs: &std::path::Path, extra: &[&str]| {
        let mut args = vec!["gmm", "--coeffs", coeffs.to_str().unwrap()];
        args.extend(extra);
        args.extend(["--out", out.to_str().unwrap()]);
        facefit(&args)
    };
    let four = dir.path().join("params.json");
    std::fs::write(
        &four,
        r#"{"scans": [{"identity": [0.1, 0.2, 0.3]}, {"identity": [1.1, -0.2, 0.5]},
            {"identity": [0.4, 0.9, -0.3]}, {"identity": [-0.7, 0.2, 1.3]}]}"#,
    )
    .unwrap();
    let two = dir.path().join("two.json");
    std::fs::write(&two, "[[0.1, 0.2, 0.3], [1.0, -0.5, 0.7]]").unwrap();
    for (coeffs, extra, expect) in [
        (
            &four,
            &["--components", "3", "--covariance", "diag"][..],
            "params.json: 4 samples in 3 dimensions cannot support 3 diag components (each \
             needs at least 2 samples); use at most 2",
        ),
        (
            &two,
            &[][..],
            "two.json: 2 sample(s) in 3 dimensions cannot support even one full component \
             (each needs at least 4); use more samples, or --covariance diag",
        ),
    ] {
        let o = run(coeffs, extra);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(expect), "{err}");
        assert!(!out.exists());
    }

    // 60 samples about the origin and one far outlier: two components leave one on it.
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut next = move || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    };
    let mut values: Vec<f64> = (0..180).map(|_| next()).collect();
    values.extend([30.0, 30.0, 30.0]);
    let outlier = dir.path().join("outlier.npy");
    write_npy(&outlier, 61, values);
    for (covariance, need) in [("full", 4), ("diag", 2)] {
        let o = run(&outlier, &["--components", "2", "--covariance", covariance]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success()
                && err.contains("fitting ")
                && err.contains("outlier.npy")
                && err.contains("of 2 holds 1.00 effective samples")
                && err.contains(&format!("fewer than the {need}"))
                && err.contains("--components auto"),
            "{covariance}: {err}"
        );
        assert!(!out.exists());

        let o = run(
            &outlier,
            &[
                "--components",
                "auto",
                "--max-components",
                "3",
                "--covariance",
                covariance,
            ],
        );
        assert!(
            o.status.success(),
            "{covariance}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let log = String::from_utf8_lossy(&o.stdout);
        assert!(
            log.contains(&format!(
                "rejected: components[1]: 1.0 samples (needs {need})"
            )) || log.contains(&format!(
                "rejected: components[0]: 1.0 samples (needs {need})"
            )),
            "{covariance}: {log}"
        );
        let prior = facefit_sampler::IdentityPrior::from_json_file(&out).unwrap();
        for (c, comp) in prior.components.iter().enumerate() {
            assert!(
                comp.weight * 61.0 > need as f64 - 0.5,
                "{covariance}: components[{c}] holds {} samples",
                comp.weight * 61.0
            );
        }
        std::fs::remove_file(&out).unwrap();
    }
}

/// A .npy cut short, or with bytes after its data, says so, with the bytes it needs and
/// finds; a dtype that is not a float is named.
#[test]
fn truncated_or_integer_npy_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("prior.json");
    let full = dir.path().join("full.npy");
    write_npy(&full, 200, (0..600).map(|i| i as f64 * 0.01).collect());
    let bytes = std::fs::read(&full).unwrap();
    let header = bytes.len() - 4800;
    let trunc = dir.path().join("trunc.npy");
    std::fs::write(&trunc, &bytes[..500]).unwrap();
    let ints = dir.path().join("ints.npy");
    write_npy(&ints, 3, vec![1i32; 6]);
    // A shape whose element count overflows 64 bits (npyz's own arithmetic overflows),
    // and a header cut inside its dictionary.
    let huge = dir.path().join("huge.npy");
    let (from, to) = (&b"(200, 3, )"[..], &b"(18446744073709551615, 3, )"[..]);
    let at = bytes[..header]
        .windows(from.len())
        .position(|w| w == from)
        .expect("the shape in the header");
    // The same header length: the longer shape takes the place of padding spaces.
    let grow = to.len() - from.len();
    let mut huge_bytes = [&bytes[..at], to, &bytes[at + from.len()..header - 1 - grow]].concat();
    assert!(
        bytes[header - 1 - grow..header - 1]
            .iter()
            .all(|&b| b == b' ')
    );
    huge_bytes.extend_from_slice(&bytes[header - 1..]);
    assert_eq!(huge_bytes.len(), bytes.len());
    std::fs::write(&huge, &huge_bytes).unwrap();
    // Bytes after the data: a shape that undercounts the rows, or two files run together.
    let long = dir.path().join("long.npy");
    std::fs::write(&long, [&bytes[..], &bytes[header..header + 24]].concat()).unwrap();
    let cut = dir.path().join("cut.npy");
    std::fs::write(&cut, &bytes[..30]).unwrap();
    for (file, expect) in [
        (
            &huge,
            "huge.npy: shape [18446744073709551615, 3] holds more elements than 64 bits count"
                .to_string(),
        ),
        (
            &cut,
            "cut.npy: not a .npy file (its header cannot be read)".to_string(),
        ),
        (
            &trunc,
            format!(
                "trunc.npy: truncated: a '<f8' array of shape [200, 3] needs 4800 bytes of \
                 data after its header, found {}",
                500 - header
            ),
        ),
        (
            &long,
            "long.npy: 24 bytes after the data: a '<f8' array of shape [200, 3] is 4800 bytes \
             after its header, found 4824"
                .to_string(),
        ),
        (
            &ints,
            "ints.npy: dtype '<i4': expected float64 or float32 data".to_string(),
        ),
    ] {
        let o = facefit(&[
            "gmm",
            "--coeffs",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(&expect), "{err}");
        assert!(!err.contains("type-string"), "{err}");
        assert!(!out.exists());
    }
}

/// `--picture` draws the fit: one panel for K = 3 (coefficients 1 and 2), every component
/// in its colour (PALETTE's first two: blue, orange) and the samples as lighter dots;
/// refused before the fit where it cannot be drawn (K = 1) or would replace the prior or
/// the coefficients, and an earlier picture is kept when the fit is refused.
#[test]
fn picture_draws_the_components_and_is_checked_first() {
    let dir = tempfile::tempdir().unwrap();
    let npy = dir.path().join("alpha.npy");
    write_npy(&npy, 400, data().iter().flatten().copied().collect());
    let (out, png) = (dir.path().join("prior.json"), dir.path().join("prior.png"));
    let args = |out: &std::path::Path, png: &std::path::Path, coeffs: &std::path::Path| {
        facefit(&[
            "gmm",
            "--coeffs",
            coeffs.to_str().unwrap(),
            "--components",
            "2",
            "--out",
            out.to_str().unwrap(),
            "--picture",
            png.to_str().unwrap(),
        ])
    };
    let o = args(&out, &png, &npy);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (460, 544));
    let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
    let (blue, orange) = ([31, 119, 180], [255, 127, 14]);
    let light = |c: [u8; 3]| c.map(|v| ((u16::from(v) + 255) / 2) as u8);
    for c in [blue, orange] {
        assert!(count(c) > 200, "{c:?}: {} pixels", count(c));
        assert!(
            count(light(c)) > 50,
            "{c:?} dots: {} pixels",
            count(light(c))
        );
    }

    // `facefit info` summarises the prior.
    let o = facefit(&["info", out.to_str().unwrap()]);
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        said.contains("(identity prior, version 1)")
            && said.contains("2 component(s) over K = 3 coefficients, full covariances")
            && said.contains("fitted to 400 samples"),
        "{said}"
    );

    let picture = std::fs::read(&png).unwrap();
    let refused = |o: std::process::Output, want: &str| {
        let e = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(!o.status.success() && e.contains(want), "{want}: {e}");
        assert!(
            o.stdout.is_empty(),
            "{}",
            String::from_utf8_lossy(&o.stdout)
        );
    };
    refused(args(&out, &out, &npy), "--picture");
    refused(args(&out, &npy, &npy), "pictures are written as PNG");
    let same = dir.path().join("both.png");
    refused(args(&same, &same, &npy), "is also the --out file");
    let single = dir.path().join("single.npy");
    write_npy(&single, 400, data().iter().map(|r| r[0]).collect());
    refused(
        args(&out, &png, &single),
        "holds 1 coefficient per sample; the picture shows pairs",
    );
    // Too few samples for two components: the fit is refused, the picture kept.
    let few = dir.path().join("few.npy");
    write_npy(&few, 5, data()[..5].iter().flatten().copied().collect());
    refused(args(&out, &png, &few), "cannot support");
    assert_eq!(std::fs::read(&png).unwrap(), picture);
}

/// With more components than fit on one line the legend wraps into rows, and every
/// component keeps a colour of its own: each of 14 components' 14 × 14 swatch is in the
/// picture, in `plot::series_colour`'s colour, none repeated.
#[test]
fn picture_legend_lists_every_component() {
    use facefit_cli::plot::series_colour;
    let dir = tempfile::tempdir().unwrap();
    let npy = dir.path().join("alpha.npy");
    write_npy(&npy, 400, data().iter().flatten().copied().collect());
    let (out, png) = (dir.path().join("prior.json"), dir.path().join("prior.png"));
    let o = facefit(&[
        "gmm",
        "--coeffs",
        npy.to_str().unwrap(),
        "--components",
        "14",
        "--covariance",
        "diag",
        "--out",
        out.to_str().unwrap(),
        "--picture",
        png.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let img = image::open(&png).unwrap().to_rgb8();
    // One panel, 460 px wide: the 14 entries need more than one legend row.
    assert_eq!(img.width(), 460);
    assert!(img.height() > 544, "height {}", img.height());
    let colours: Vec<image::Rgb<u8>> = (0..14).map(series_colour).collect();
    for (c, colour) in colours.iter().enumerate() {
        assert!(
            !colours[..c].contains(colour),
            "component {}: colour {colour:?} repeated",
            c + 1
        );
        // A filled 14 × 14 square of this colour somewhere below the panel.
        let below = 50 + 450;
        let has_swatch = (below..img.height() - 14).any(|y| {
            (0..img.width() - 14).any(|x| {
                (0..14).all(|dy| (0..14).all(|dx| img.get_pixel(x + dx, y + dy) == colour))
            })
        });
        assert!(has_swatch, "component {}: no legend swatch", c + 1);
    }
}
