//! The generator's Random123 known answers and the project's vectors (models/README.md §11).

mod common;

use evadrive_engine::rng::{self, Purpose};

#[test]
fn random123_known_answers() {
    let cases: [([u32; 4], [u32; 2], [u32; 4]); 3] = [
        (
            [0; 4],
            [0; 2],
            [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8],
        ),
        (
            [u32::MAX; 4],
            [u32::MAX; 2],
            [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd],
        ),
        (
            [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
            [0xa4093822, 0x299f31d0],
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1],
        ),
    ];
    for (ctr, key, want) in cases {
        assert_eq!(rng::philox4x32_10(ctr, key), want);
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * b.abs().max(1.0)
}

/// Every row of README §11's table: raw words and uniforms bit for bit, normals and Gumbel
/// values to float64 rounding.
#[test]
fn project_vectors() {
    let readme = std::fs::read_to_string(common::repo().join("models/README.md")).unwrap();
    let start = readme.find("<!-- BEGIN RNG_TABLE -->").expect("RNG table");
    let end = readme
        .find("<!-- END RNG_TABLE -->")
        .expect("RNG table end");
    let mut rows = 0;
    for line in readme[start..end].lines().filter(|l| l.starts_with("| `")) {
        let f: Vec<&str> = line
            .split('|')
            .map(|c| c.trim().trim_matches('`'))
            .filter(|c| !c.is_empty())
            .collect();
        let seed = u64::from_str_radix(f[0].trim_start_matches("0x"), 16).unwrap();
        let round: u32 = f[1].parse().unwrap();
        let purpose = match f[2] {
            "1" => Purpose::Noise,
            "2" => Purpose::Gumbel,
            p => panic!("purpose {p}"),
        };
        let index: u32 = f[3].parse().unwrap();
        let want: Vec<u32> = f[4..8]
            .iter()
            .map(|w| u32::from_str_radix(w, 16).unwrap())
            .collect();
        let w = rng::draw(seed, round, purpose, index);
        assert_eq!(w.to_vec(), want, "{line}");
        let u: f64 = f[8].parse().unwrap();
        assert_eq!(rng::uniform(w[0]), u, "{line}");
        let normal: f64 = f[9].parse().unwrap();
        assert!(close(rng::box_muller(w[0], w[1]), normal), "{line}");
        let gumbel: f64 = f[10].parse().unwrap();
        assert!(close(rng::gumbel_of(w[0]), gumbel), "{line}");
        rows += 1;
    }
    assert!(rows >= 8, "only {rows} rows in README §11");
}
