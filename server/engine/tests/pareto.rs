//! The Rust Pareto functions on adversarial cases whose answers come from pymoo 0.6.2
//! (fixture written by models/tests/make_pareto_fixture.py).

mod common;

use evadrive_engine::pareto::{self, Reward};
use serde_json::Value;

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| match x {
            Value::String(s) if s == "inf" => f64::INFINITY,
            x => x.as_f64().unwrap(),
        })
        .collect()
}

fn same(got: &[f64], want: &[f64]) -> bool {
    got.len() == want.len()
        && got.iter().zip(want).all(|(&a, &b)| {
            if b.is_infinite() {
                a == b
            } else {
                (a - b).abs() <= 1e-12
            }
        })
}

#[test]
fn pareto_matches_pymoo() {
    let path = common::repo().join("server/engine/tests/fixtures/pareto_cases.json");
    let fixture: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let cases = fixture["cases"].as_array().unwrap();
    assert!(cases.len() >= 20);
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let points: Vec<Reward> = case["points"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| floats(p).try_into().unwrap())
            .collect();
        let want_ranks: Vec<u32> = case["ranks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_u64().unwrap() as u32)
            .collect();
        let ranks = pareto::non_dominated_ranks(&points);
        assert_eq!(ranks, want_ranks, "{name}: ranks");
        let front = pareto::front(&ranks);
        let want_front: Vec<usize> = case["front"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(front, want_front, "{name}: front");
        let got = pareto::crowding_distance(&points);
        assert!(
            same(&got, &floats(&case["crowding_points"])),
            "{name}: crowding {got:?}"
        );
        let fp: Vec<Reward> = front.iter().map(|&i| points[i]).collect();
        let got = pareto::crowding_distance(&fp);
        assert!(
            same(&got, &floats(&case["crowding_front"])),
            "{name}: front crowding {got:?}"
        );
    }
}

#[test]
fn guidance_and_final_pick_break_ties_low() {
    // Equal logits and a seed: the draw is the Gumbel argmax, lowest index on exact ties.
    let front = [2usize, 5, 7];
    let g = pareto::guidance(&front, &[f64::INFINITY; 3], 0.5, 8, 4, 42, 0);
    for (m, &pick) in g.iter().enumerate() {
        let best = front
            .iter()
            .copied()
            .max_by(|&a, &b| {
                let ga = evadrive_engine::rng::gumbel(42, 0, (m * 8 + a) as u32);
                let gb = evadrive_engine::rng::gumbel(42, 0, (m * 8 + b) as u32);
                ga.partial_cmp(&gb).unwrap().then(b.cmp(&a))
            })
            .unwrap();
        assert_eq!(pick, best);
    }
    let r: Vec<Reward> = vec![[0.5; 5], [0.5; 5], [0.1, 0.9, 0.5, 0.5, 0.5]];
    assert_eq!(pareto::select_final(&[0, 1, 2], &r, &[0.2; 5]), 0);
    assert_eq!(
        pareto::select_final(&[0, 1, 2], &r, &[0.0, 1.0, 0.0, 0.0, 0.0]),
        2
    );
}
