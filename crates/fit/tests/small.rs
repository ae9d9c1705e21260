//! Checks on a small hand-made model (a 6 × 6 grid "face" with a rig): the whole loss's
//! gradients against finite differences, the tape's forward pass against the model's
//! reference evaluator, and synthetic scans' determinism.

use facefit_autodiff::gradcheck::{GradCheck, check_gradients_with};
use facefit_autodiff::{Graph, NoTape, Tensor};
use facefit_fit::problem::{Basis, N_POSE, Params, Problem, Vars, forward, loss};
use facefit_fit::synth::{SynthOptions, synth_scan};
use facefit_fit::{TrainConfig, Weights};
use facefit_mesh::Topology;
use facefit_model::forward::Theta;
use facefit_model::skeleton::Skeleton;
use facefit_model::{Evaluator, FaceModel, Region};
use faer::Mat;

fn rnd(seed: &mut u64) -> f64 {
    *seed = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*seed >> 11) as f64 / (1u64 << 53) as f64) - 0.5
}

/// A gently curved 6 × 6 grid of quads; influences blend from base (bottom row) to neck,
/// with the jaw on the lower-middle vertices and the eyes on two upper ones.
fn small_model(k: usize, e: usize) -> FaceModel {
    let n = 6;
    let mut template = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let (x, y) = (j as f64 - 2.5, i as f64 - 2.5);
            template.push([x, y, 0.1 * (x * x + y * y).sqrt() + 0.05 * x * y]);
        }
    }
    let mut quads = Vec::new();
    for i in 0..n - 1 {
        for j in 0..n - 1 {
            let v = (i * n + j) as u32;
            quads.push(vec![v, v + 1, v + n as u32 + 1, v + n as u32]);
        }
    }
    let nv = n * n;
    let mut s = 7u64;
    let identity_basis = Mat::from_fn(3 * nv, k, |_, _| 0.3 * rnd(&mut s));
    let expression_basis = Mat::from_fn(3 * nv, e, |_, _| 0.2 * rnd(&mut s));
    let skin_weights = (0..nv)
        .map(|v| {
            let row = v / n;
            let mut w = [0.0; 5];
            let base = if row == 0 {
                0.7
            } else if row == 1 {
                0.3
            } else {
                0.0
            };
            w[0] = base;
            let rest = 1.0 - base;
            if (1..3).contains(&row) && (2..4).contains(&(v % n)) {
                w[2] = 0.6 * rest;
                w[1] = 0.4 * rest;
            } else if v == 4 * n + 1 {
                w[3] = rest;
            } else if v == 4 * n + 4 {
                w[4] = rest;
            } else {
                w[1] = rest;
            }
            w
        })
        .collect();
    let regressor = [
        vec![(2, 0.5), (3, 0.5)],
        vec![(8, 0.5), (9, 0.5)],
        vec![(25, 1.0)],
        vec![(28, 1.0)],
    ];
    FaceModel {
        topology: Topology::from_polygons(&quads),
        template,
        identity_basis,
        expression_basis,
        expression_names: (0..e).map(|i| format!("expr{i}")).collect(),
        skeleton: Skeleton {
            limits: Skeleton::default_limits(),
            regressor,
        },
        skin_weights,
        landmarks: vec![],
        regions: vec![Region {
            name: "face".into(),
            first: 0,
            last: nv as u32 - 1,
        }],
        notes: vec![],
    }
}

fn random_params(model: &FaceModel, k: usize, n: usize, seed: u64) -> Params {
    let mut s = seed;
    let nv = model.n_vertices();
    let e = model.n_expressions();
    Params {
        basis: Tensor::from_fn(3 * nv, k, |_, _| 0.3 * rnd(&mut s)),
        identity: Tensor::from_fn(k, n, |_, _| rnd(&mut s)),
        // Some weights outside [0, 1] so that the barrier is active (away from its kinks).
        expression: Tensor::from_fn(e, n, |i, j| {
            if (i + j) % 3 == 0 {
                1.2
            } else {
                0.5 + 0.6 * rnd(&mut s)
            }
        }),
        pose: Tensor::from_fn(N_POSE, n, |r, c| {
            if r == 3 && c == 0 {
                -0.3
            } else {
                0.3 * rnd(&mut s)
            }
        }),
        translation: Tensor::from_fn(3, n, |_, _| rnd(&mut s)),
    }
}

fn all_on() -> Weights {
    Weights {
        vertex: 1.0,
        normal: 0.5,
        expression_barrier: 10.0,
        pose_barrier: 10.0,
        identity_l2: 0.1,
        basis_l2: 0.1,
        smoothness: 0.1,
        edge_length: 0.01,
        curvature: 0.1,
        degenerate: 1.0,
    }
}

fn scans_from(model: &FaceModel, p: &Params) -> Vec<Vec<[f64; 3]>> {
    let ev = Evaluator::<f64>::new(model);
    (0..p.n_scans())
        .map(|c| {
            let t = theta_of(p, c);
            facefit_model::forward::to_points(&ev.pose(&t))
        })
        .collect()
}

fn theta_of(p: &Params, c: usize) -> Theta<f64> {
    Theta {
        identity: (0..p.identity.rows())
            .map(|i| p.identity.get(i, c))
            .collect(),
        expression: (0..p.expression.rows())
            .map(|i| p.expression.get(i, c))
            .collect(),
        pose: std::array::from_fn(|j| std::array::from_fn(|a| p.pose.get(3 * j + a, c))),
        translation: std::array::from_fn(|a| p.translation.get(a, c)),
    }
}

#[test]
fn tape_forward_matches_the_model_evaluator() {
    let (k, e, n) = (3, 2, 4);
    let model = small_model(k, e);
    let mut p = random_params(&model, k, n, 11);
    p.basis = Tensor::from_mat(model.identity_basis.as_ref());
    let scans = scans_from(&model, &p);
    let problem = Problem::new(&model, &scans, None, "face").unwrap();
    let mut g = NoTape;
    let v = Vars::on(&mut g, &p, Basis::Learned);
    let fw = forward(&mut g, &problem, &v);
    let posed = g.value(&fw.posed);
    for (c, scan) in scans.iter().enumerate() {
        for (r, want) in scan.iter().flatten().enumerate() {
            assert!(
                (posed.get(r, c) - want).abs() < 1e-12,
                "scan {c} row {r}: {} vs {want}",
                posed.get(r, c)
            );
        }
    }
}

#[test]
fn whole_loss_gradients_match_finite_differences() {
    let (k, e, n) = (2, 2, 3);
    let model = small_model(k, e);
    let truth = random_params(&model, k, n, 3);
    let mut scans = scans_from(&model, &truth);
    let mut s = 99u64;
    for p in scans.iter_mut().flatten() {
        for x in p.iter_mut() {
            *x += 0.05 * rnd(&mut s);
        }
    }
    let problem = Problem::new(&model, &scans, None, "face").unwrap();
    let start = random_params(&model, k, n, 5);
    let w = all_on();
    let inputs: Vec<Tensor> = start.groups().iter().map(|t| (*t).clone()).collect();
    let f = |tape: &mut facefit_autodiff::Tape, x: &[facefit_autodiff::Var]| {
        let v = Vars {
            basis: x[0],
            identity: x[1],
            expression: x[2],
            pose: x[3],
            translation: x[4],
        };
        loss(tape, &problem, &v, &w, Basis::Learned).total
    };
    check_gradients_with(
        f,
        &inputs,
        GradCheck {
            rtol: 1e-5,
            ..GradCheck::default()
        },
    )
    .unwrap();
}

/// With an expression floor the loss and its gradients are those of the model whose `Ψ`
/// has the dropped entries zero, and only they differ from the exact loss: one
/// expression's column is scaled below the floor, so the floor drops it.
#[test]
fn the_expression_floor_drops_only_what_lies_below_it() {
    let (k, e, n) = (2, 3, 3);
    let mut model = small_model(k, e);
    for r in 0..model.expression_basis.nrows() {
        model.expression_basis[(r, 1)] *= 1e-5;
    }
    let truth = random_params(&model, k, n, 3);
    let scans = scans_from(&model, &truth);
    let start = random_params(&model, k, n, 5);
    let w = all_on();
    let run = |model: &FaceModel, floor: f64| {
        let mut problem = Problem::new(model, &scans, None, "face").unwrap();
        problem.set_expression_floor(floor);
        let kept = problem.expression_blocks.kept();
        let mut tape = facefit_autodiff::Tape::new();
        let v = Vars::on(&mut tape, &start, Basis::Learned);
        let l = loss(&mut tape, &problem, &v, &w, Basis::Learned);
        let value = tape.value(&l.total).item();
        let grads = tape.backward(l.total);
        let g: Vec<Tensor> = v
            .groups()
            .iter()
            .map(|h| grads.wrt(**h).expect("every group has a gradient").clone())
            .collect();
        (kept, value, g)
    };
    let (kept, floored, g_floored) = run(&model, 1e-5);
    assert!((kept - 2.0 / 3.0).abs() < 1e-12, "kept {kept}");
    let mut zeroed = model.clone();
    for r in 0..zeroed.expression_basis.nrows() {
        zeroed.expression_basis[(r, 1)] = 0.0;
    }
    let (_, want, g_want) = run(&zeroed, 0.0);
    assert!(
        (floored - want).abs() <= 1e-12 * want.abs(),
        "{floored} against {want}"
    );
    for (a, b) in g_floored.iter().zip(&g_want) {
        let scale = b.max_abs();
        let same = a.as_slice().iter().zip(b.as_slice());
        assert!(
            same.into_iter()
                .all(|(x, y)| (x - y).abs() <= 1e-12 * scale)
        );
    }
    let (kept_exact, exact, _) = run(&model, 0.0);
    assert_eq!(kept_exact, 1.0);
    assert!(exact != floored && (exact - floored).abs() <= 1e-6 * exact.abs());
}

/// With `products = "f32"` the loss and every group's gradient agree with the `f64`
/// step to `f32` rounding of the dense products.
#[test]
fn f32_products_change_the_loss_and_gradients_only_by_rounding() {
    let (k, e, n) = (2, 2, 3);
    let model = small_model(k, e);
    let truth = random_params(&model, k, n, 3);
    let scans = scans_from(&model, &truth);
    let start = random_params(&model, k, n, 5);
    let w = all_on();
    let run = |products: facefit_fit::Products| {
        let mut problem = Problem::new(&model, &scans, None, "face").unwrap();
        problem.products = products;
        let mut tape = facefit_autodiff::Tape::new();
        let v = Vars::on(&mut tape, &start, Basis::Learned);
        let l = loss(&mut tape, &problem, &v, &w, Basis::Learned);
        let value = tape.value(&l.total).item();
        let grads = tape.backward(l.total);
        let handles = v.groups();
        let g: Vec<Tensor> = handles
            .iter()
            .map(|h| grads.wrt(**h).expect("every group has a gradient").clone())
            .collect();
        (value, g)
    };
    let (v64, g64) = run(facefit_fit::Products::F64);
    let (v32, g32) = run(facefit_fit::Products::F32);
    assert!(
        (v32 - v64).abs() <= 1e-5 * v64.abs(),
        "loss {v32} against {v64}"
    );
    for (i, (a, b)) in g32.iter().zip(&g64).enumerate() {
        let scale = b.max_abs();
        let err = a
            .as_slice()
            .iter()
            .zip(b.as_slice())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(
            err <= 1e-4 * scale,
            "group {i}: error {err} against {scale}"
        );
    }
}

#[test]
fn synth_is_deterministic_per_seed_and_index() {
    let model = small_model(3, 2);
    let ev = Evaluator::<f64>::new(&model);
    let opts = SynthOptions {
        seed: 42,
        ..SynthOptions::default()
    };
    let a = synth_scan(&model, &ev, &opts, 3);
    let b = synth_scan(&model, &ev, &opts, 3);
    assert_eq!(a, b);
    let c = synth_scan(&model, &ev, &opts, 4);
    assert_ne!(a.positions, c.positions);
    let neutral = synth_scan(
        &model,
        &ev,
        &SynthOptions {
            neutral: true,
            ..opts
        },
        3,
    );
    assert!(neutral.params.expression.is_empty());
    assert!(
        neutral
            .params
            .pose
            .values()
            .all(|p| p.iter().all(|x| *x == 0.0))
    );
}

#[test]
fn config_rejects_unknown_keys_and_negative_weights_naming_them() {
    let text = include_str!("../../../fit/default.toml");
    let path = std::path::Path::new("recipe.toml");
    assert!(TrainConfig::parse(text, path).is_ok());
    let bad = text.replace("vertex = 1.0", "vertex = -1.0");
    let e = TrainConfig::parse(&bad, path).unwrap_err().to_string();
    assert!(
        e.contains("recipe.toml") && e.contains("weights.vertex"),
        "{e}"
    );
    let bad = text.replace("expression_floor = 1e-4", "expression_floor = -1e-4");
    let e = TrainConfig::parse(&bad, path).unwrap_err().to_string();
    assert!(
        e.contains("recipe.toml") && e.contains("expression_floor"),
        "{e}"
    );
    let missing = text.replace("expression_floor = 1e-4", "");
    let e = TrainConfig::parse(&missing, path).unwrap_err().to_string();
    assert!(e.contains("expression_floor"), "{e}");
    let bad = format!("{text}\nbogus_key = 1\n");
    let e = TrainConfig::parse(&bad, path).unwrap_err().to_string();
    assert!(e.contains("recipe.toml") && e.contains("bogus_key"), "{e}");
    // A top-level key written at the end lands in the last table; the error says where
    // it belongs, as it does for a table's key written in another table.
    let bad = format!("{}\nmax_iters = 5\n", text.replace("max_iters = 10", ""));
    let e = TrainConfig::parse(&bad, path).unwrap_err().to_string();
    assert!(
        e.contains("unknown field `max_iters`")
            && e.contains("`max_iters` is a top-level key")
            && e.contains("put it above the first header"),
        "{e}"
    );
    // Counts that would run the silent initialisation for hours, or skip it.
    for (from, to, want) in [
        (
            "init_rounds = 4",
            "init_rounds = 100000",
            "init_rounds = 100000: must lie in [1, 100]",
        ),
        (
            "init_rounds = 4",
            "init_rounds = 0",
            "init_rounds = 0: must lie in [1, 100]",
        ),
        (
            "init_smoothing = 6",
            "init_smoothing = 5000",
            "init_smoothing = 5000: must lie in [0, 1000]",
        ),
        // A fraction above 1 would raise the rate (it overflowed the loss).
        (
            "final_fraction = 0.05",
            "final_fraction = 1.5",
            "final_fraction = 1.5: must lie in [0, 1]",
        ),
        (
            "beta1 = 0.9",
            "beta1 = 1.0",
            "adam.beta1 = 1: must lie in [0, 1)",
        ),
        (
            "eps = 1e-8",
            "eps = -1e-8",
            "adam.eps = -0.00000001: must be a finite number ≥ 0",
        ),
        (
            "pose = 2e-4",
            "pose = -0.5",
            "learning_rates.pose = -0.5: must be a finite number ≥ 0",
        ),
    ] {
        let e = TrainConfig::parse(&text.replace(from, to), path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("recipe.toml") && e.contains(want), "{e}");
    }
    let bad = text.replace("[adam]", "[adam]\nnormal = 0.1");
    let e = TrainConfig::parse(&bad, path).unwrap_err().to_string();
    assert!(e.contains("`normal` belongs in the [weights] table"), "{e}");
}

/// A checkpoint holds the recipe it was trained with, every value exact (random weights,
/// so that a float that does not read back shows); one without it reads as `None`, and a
/// recipe that breaks the contract is refused naming the checkpoint.
#[test]
fn a_checkpoint_holds_its_recipe_exactly() {
    let (k, e, n) = (2, 2, 3);
    let model = small_model(k, e);
    let truth = random_params(&model, k, n, 3);
    let problem = Problem::new(&model, &scans_from(&model, &truth), None, "face").unwrap();
    let mut config = TrainConfig::default_recipe();
    let mut s = 17u64;
    config.weights.normal = rnd(&mut s).abs();
    config.learning_rates.basis = rnd(&mut s).abs() * 1e-3;
    config.max_iters = 7;
    let trainer = facefit_fit::Trainer::new(problem, config.clone(), truth, Basis::Learned);
    let bytes = trainer.checkpoint();
    let path = std::path::Path::new("run/checkpoint.bin");
    let back = facefit_fit::checkpoint_config(&bytes, path).unwrap();
    assert_eq!(back.as_ref(), Some(&config));
    assert!(config.differences(back.as_ref().unwrap()).is_empty());
    let defaults = TrainConfig::default_recipe();
    assert_eq!(
        config.differences(&defaults),
        ["learning_rates.basis", "max_iters", "weights.normal"]
    );

    // The header without its recipe, and with a negative weight in it.
    let nl = bytes.iter().position(|&b| b == b'\n').unwrap();
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[..nl]).unwrap();
    let with_header = |h: &serde_json::Value| {
        let mut b = serde_json::to_vec(h).unwrap();
        b.extend_from_slice(&bytes[nl..]);
        b
    };
    header["config"]["weights"]["vertex"] = serde_json::json!(-1.0);
    let e = facefit_fit::checkpoint_config(&with_header(&header), path)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("run/checkpoint.bin") && e.contains("weights.vertex"),
        "{e}"
    );
    header.as_object_mut().unwrap().remove("config");
    assert!(
        facefit_fit::checkpoint_config(&with_header(&header), path)
            .unwrap()
            .is_none()
    );
}

/// A checkpoint holds what its run was trained on: the scans' names and fingerprints and
/// the vertex term's region read back as written. A scan moved by one bit, renamed, left
/// out or reordered is told apart, the region is not compared, and a checkpoint without
/// the record reads as `None`.
#[test]
fn a_checkpoint_holds_what_its_run_was_trained_on() {
    let (k, e, n) = (2, 2, 3);
    let model = small_model(k, e);
    let truth = random_params(&model, k, n, 5);
    let scans = scans_from(&model, &truth);
    let problem = Problem::new(&model, &scans, None, "face").unwrap();
    let names: Vec<String> = (0..n).map(|i| format!("scan_{i:04}.ply")).collect();
    let data = facefit_fit::TrainingData::new(names.clone(), &scans, Some("face".into()), &model);
    let mut trainer = facefit_fit::Trainer::new(
        problem,
        TrainConfig::default_recipe(),
        truth,
        Basis::Learned,
    );
    let path = std::path::Path::new("run/checkpoint.bin");
    let without = trainer.checkpoint();
    assert_eq!(facefit_fit::checkpoint_data(&without, path).unwrap(), None);
    trainer.data = Some(data.clone());
    let bytes = trainer.checkpoint();
    let back = facefit_fit::checkpoint_data(&bytes, path).unwrap().unwrap();
    assert_eq!(back, data);
    assert!(data.same_scans(&back).is_ok());
    // Restoring is unaffected by the record.
    trainer.restore(&bytes, path).unwrap();

    let mut moved = scans.clone();
    let x = &mut moved[1][7][2];
    *x = f64::from_bits(x.to_bits() ^ 1);
    let other = facefit_fit::TrainingData::new(names.clone(), &moved, None, &model);
    let e = data.same_scans(&other).unwrap_err();
    assert!(
        e.contains("scan_0001.ply") && e.contains("coordinates"),
        "{e}"
    );
    let mut renamed = names.clone();
    renamed[2] = "other.ply".into();
    let e = data
        .same_scans(&facefit_fit::TrainingData::new(
            renamed, &scans, None, &model,
        ))
        .unwrap_err();
    assert!(
        e.contains("scan 2 is other.ply") && e.contains("scan_0002.ply"),
        "{e}"
    );
    let e = data
        .same_scans(&facefit_fit::TrainingData::new(
            names[..2].to_vec(),
            &scans[..2],
            None,
            &model,
        ))
        .unwrap_err();
    assert!(e.contains("2 scans") && e.contains("trained on 3"), "{e}");
    let (mut swapped_names, mut swapped) = (names.clone(), scans.clone());
    swapped_names.swap(0, 1);
    swapped.swap(0, 1);
    assert!(
        data.same_scans(&facefit_fit::TrainingData::new(
            swapped_names,
            &swapped,
            None,
            &model
        ))
        .is_err()
    );
    assert!(
        data.same_scans(&facefit_fit::TrainingData::new(
            names.clone(),
            &scans,
            None,
            &model
        ))
        .is_ok()
    );

    // Another base model (its template moved by one bit) is told apart; a record without
    // a model fingerprint (an older checkpoint) is not compared.
    let mut other_model = model.clone();
    other_model.template[3][1] = f64::from_bits(other_model.template[3][1].to_bits() ^ 1);
    let moved = facefit_fit::TrainingData::new(names.clone(), &scans, None, &other_model);
    assert!(data.same_scans(&moved).is_ok());
    let e = data.same_model(&moved).unwrap_err();
    assert!(e.contains("template, expressions or skin weights"), "{e}");
    assert!(
        data.same_model(&facefit_fit::TrainingData::new(
            names.clone(),
            &scans,
            None,
            &model
        ))
        .is_ok()
    );
    let older = facefit_fit::TrainingData {
        model: None,
        ..data.clone()
    };
    assert!(older.same_model(&moved).is_ok());

    // A record whose lists disagree is refused, naming the checkpoint.
    let nl = bytes.iter().position(|&b| b == b'\n').unwrap();
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[..nl]).unwrap();
    header["data"]["fingerprints"].as_array_mut().unwrap().pop();
    let mut b = serde_json::to_vec(&header).unwrap();
    b.extend_from_slice(&bytes[nl..]);
    let e = facefit_fit::checkpoint_data(&b, path)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("run/checkpoint.bin") && e.contains("fingerprints"),
        "{e}"
    );
}

/// A checkpoint is checked whole when it is read: a header that disagrees with itself or
/// with the arrays after it (another version, a step count or loss missing, bytes left
/// over, a moment of another shape), or an array holding a NaN, is refused by every
/// reader, naming the checkpoint and the field; the checkpoint as written restores
/// exactly.
#[test]
fn a_checkpoint_that_disagrees_with_itself_is_refused_naming_the_field() {
    let (k, e, n) = (2, 2, 3);
    let model = small_model(k, e);
    let truth = random_params(&model, k, n, 9);
    let scans = scans_from(&model, &truth);
    let problem = Problem::new(&model, &scans, None, "face").unwrap();
    let mut trainer = facefit_fit::Trainer::new(
        problem.clone(),
        TrainConfig::default_recipe(),
        truth.clone(),
        Basis::Learned,
    );
    for _ in 0..3 {
        trainer.step().unwrap();
    }
    let bytes = trainer.checkpoint();
    let path = std::path::Path::new("run/checkpoint.bin");
    assert_eq!(facefit_fit::check_checkpoint(&bytes, path).unwrap(), 3);
    let mut back = facefit_fit::Trainer::new(
        problem.clone(),
        TrainConfig::default_recipe(),
        truth.clone(),
        Basis::Learned,
    );
    back.restore(&bytes, path).unwrap();
    assert_eq!(back.iteration, 3);
    assert_eq!(back.history, trainer.history);
    assert_eq!(
        back.params.basis.as_slice(),
        trainer.params.basis.as_slice()
    );
    assert_eq!(back.adam[4].v.as_slice(), trainer.adam[4].v.as_slice());

    let nl = bytes.iter().position(|&b| b == b'\n').unwrap();
    let header: serde_json::Value = serde_json::from_slice(&bytes[..nl]).unwrap();
    let with = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut h = header.clone();
        edit(&mut h);
        let mut b = serde_json::to_vec(&h).unwrap();
        b.extend_from_slice(&bytes[nl..]);
        b
    };
    let mut trailing = bytes.clone();
    trailing.extend_from_slice(&[0u8; 16]);
    // The first value of identity.v (the fourth array's moments: basis, identity,
    // expression, pose and translation come first, then basis.m, basis.v, identity.m,
    // identity.v) set to NaN, and to −1.
    let offset_of = |array: usize| {
        let shapes = header["arrays"].as_array().unwrap();
        nl + 1
            + shapes[..array]
                .iter()
                .map(|s| (s[1][0].as_u64().unwrap() * s[1][1].as_u64().unwrap() * 8) as usize)
                .sum::<usize>()
    };
    assert_eq!(header["arrays"][8][0], "identity.v");
    let with_value = |array: usize, x: f64| {
        let mut b = bytes.clone();
        let at = offset_of(array);
        b[at..at + 8].copy_from_slice(&x.to_le_bytes());
        b
    };
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "version 2",
            with(&|h| h["version"] = 2.into()),
            "version 2: this reader reads version 1",
        ),
        (
            "adam_t of 2",
            with(&|h| h["adam_t"] = serde_json::json!([3, 3])),
            "adam_t: 2 entries, expected 5",
        ),
        (
            "adam_t past the iteration",
            with(&|h| h["adam_t"] = serde_json::json!([3, 3, 9, 3, 3])),
            "adam_t: expression has taken 9 steps, past iteration 3",
        ),
        (
            "16 trailing bytes",
            trailing,
            "16 bytes after the last array (translation.v), expected none",
        ),
        (
            "iteration 1",
            with(&|h| h["iteration"] = 1.into()),
            "history: 3 losses for iteration 1",
        ),
        (
            "iteration 10^6",
            with(&|h| h["iteration"] = 1_000_000.into()),
            "history: 3 losses for iteration 1000000",
        ),
        (
            "iteration -1",
            with(&|h| h["iteration"] = (-1).into()),
            "iteration: expected the number of iterations taken",
        ),
        (
            "no history",
            with(&|h| {
                h.as_object_mut().unwrap().remove("history");
            }),
            "history: missing",
        ),
        (
            "arrays renamed",
            with(&|h| h["arrays"][2][0] = "expressions".into()),
            "arrays[2]: expressions, expected expression",
        ),
        (
            "a moment of another shape",
            with(&|h| h["arrays"][7][1] = serde_json::json!([k, n + 1])),
            "arrays: identity.m has shape [2, 4], identity has [2, 3]",
        ),
        (
            "a NaN",
            with_value(8, f64::NAN),
            "identity.v: NaN at row 0, column 0",
        ),
        (
            "a negative second moment",
            with_value(8, -1.0),
            "identity.v: -1 at row 0, column 0; second moments are ≥ 0",
        ),
        (
            "truncated",
            bytes[..bytes.len() - 8].to_vec(),
            "translation.v: truncated",
        ),
    ];
    for (what, b, want) in &cases {
        let e = facefit_fit::check_checkpoint(b, path)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("run/checkpoint.bin: ") && e.contains(want),
            "{what}: {e}"
        );
        let e = back.restore(b, path).unwrap_err().to_string();
        assert!(e.contains(want), "{what}: restore: {e}");
        let e = facefit_fit::checkpoint_config(b, path)
            .unwrap_err()
            .to_string();
        assert!(e.contains(want), "{what}: checkpoint_config: {e}");
    }
    // A refused restore leaves the trainer as it was.
    assert_eq!(back.iteration, 3);
    assert_eq!(
        back.params.basis.as_slice(),
        trainer.params.basis.as_slice()
    );
}
