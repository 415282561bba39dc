//! Random sites: every draw is a valid scenario of the size asked for, the same seed draws the
//! same site, and `solvable_site` hands out only sites the oracle solves.

use sitecrew_env::generate::{SiteSpec, random_site, solvable_site};
use sitecrew_env::policy::{self, Policy, oracle::OraclePolicy};
use sitecrew_env::{Role, Scenario};

#[test]
fn draws_are_valid_sites_of_the_size_asked_for() {
    for seed in 0..40 {
        for spec in [
            SiteSpec { robots: 3, bricks: 1, moving: 0 },
            SiteSpec { robots: 4, bricks: 2, moving: 1 },
            SiteSpec { robots: 6, bricks: 8, moving: 2 },
        ] {
            let text = random_site(seed, spec).unwrap_or_else(|e| panic!("seed {seed} {spec:?}: {e}"));
            let s = Scenario::from_toml(&text, "drawn").expect("a drawn site validates");
            assert_eq!(s.robots.len(), spec.robots);
            assert_eq!(s.schedule.bricks, spec.bricks);
            assert_eq!(s.site.moving_obstacles.len(), spec.moving);
            for role in Role::ALL {
                assert!(s.robots.iter().any(|r| r.role == role), "seed {seed}: no {role:?}");
            }
            assert_eq!(random_site(seed, spec).unwrap(), text, "seed {seed}: the same seed draws the same site");
        }
    }
    assert_ne!(random_site(1, SiteSpec::default()).unwrap(), random_site(2, SiteSpec::default()).unwrap());
    assert!(random_site(0, SiteSpec { robots: 2, ..SiteSpec::default() }).is_err());
}

#[test]
fn solvable_sites_are_solved_by_the_oracle() {
    let (text, seed, rate) = solvable_site(100, SiteSpec::default(), 200, 0.99, 50).expect("a solvable site");
    assert!(seed >= 100 && rate >= 0.99, "seed {seed}, rate {rate}");
    let scenario = Scenario::from_toml(&text, "drawn").unwrap();
    // Seeds the check did not use.
    let make = |_: u64| -> Box<dyn Policy + Send> { Box::new(OraclePolicy::default()) };
    let runs = policy::run_episodes(&scenario, 1000..1200, &make).unwrap();
    let solved = runs.iter().filter(|m| m.success()).count();
    assert!(solved >= 188, "the oracle solved {solved} of 200 fresh episodes");
}

/// The generated sites the learning benchmarks train on (docs/sites) load and validate.
#[test]
fn the_benchmarked_generated_sites_load() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/sites");
    let mut loaded = 0;
    for entry in std::fs::read_dir(&dir).expect("docs/sites exists") {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let s = Scenario::load(path.to_str().unwrap()).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert!(s.robots.len() >= 4 && !s.site.moving_obstacles.is_empty(), "{}", path.display());
            loaded += 1;
        }
    }
    assert!(loaded >= 3, "only {loaded} sites in {}", dir.display());
}
