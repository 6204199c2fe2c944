//! A text drawing of the state, for `fairgne env show` and `replay --render`.

use std::fmt::Write as _;

use crate::grid::{HEIGHT, Station, Tile, WIDTH};
use crate::{Hospital, N_AGENTS};

impl Hospital {
    /// The grid (agents as `<id><arrow>` with the arrow pointing at the station they face,
    /// stations by two-letter code, `.` for free floor), then every stack bottom first and
    /// every agent's hand, energy and workload.
    pub fn render(&self) -> String {
        let sc = self.scenario();
        let mut out = String::new();
        let _ = write!(
            out,
            "round {}/{}  H {:.2}  compressions {}/{}  breaths {}/{}",
            self.t(),
            sc.episode_limit,
            self.potential(),
            self.compressions(),
            sc.n_compressions,
            self.breaths(),
            sc.n_breaths,
        );
        if let Some(s) = self.board_placed() {
            let _ = write!(out, "  board placed at {s}");
        }
        if self.chest_compressed() {
            out.push_str("  chest_compressed");
        }
        if self.rescue_breathed() {
            out.push_str("  rescue_breathed");
        }
        out.push('\n');
        out.push_str("   ");
        for x in 0..WIDTH {
            let _ = write!(out, "{x:>4}");
        }
        out.push('\n');
        for y in (0..HEIGHT).rev() {
            let _ = write!(out, "{y:>3}");
            for x in 0..WIDTH {
                let here = Tile::new(x, y);
                let cell = if let Some(s) = Station::ALL.into_iter().find(|s| s.tile() == here) {
                    s.code().to_owned()
                } else if let Some(a) = (0..N_AGENTS).find(|&a| self.agent_tile(a) == here) {
                    format!("{a}{}", arrow(here, self.agent_station(a).tile()))
                } else {
                    ".".to_owned()
                };
                let _ = write!(out, "{cell:>4}");
            }
            out.push('\n');
        }
        out.push_str("stacks (bottom first):\n");
        for s in Station::ALL {
            let items: Vec<&str> = self.stack(s).iter().map(|i| i.name()).collect();
            let items = if items.is_empty() {
                "-".to_owned()
            } else {
                items.join(", ")
            };
            let _ = writeln!(out, "  {:<13}({}) {items}", s.name(), s.code());
        }
        out.push_str("agents:\n");
        let w = self.workloads();
        for a in 0..N_AGENTS {
            let sk = self.skills(a);
            let _ = writeln!(
                out,
                "  {a} at {} facing {}, holds {}, energy {}{}, skills {}/{}, workload {}",
                self.agent_tile(a),
                self.agent_station(a),
                self.held(a).map_or("-", |i| i.name()),
                self.energy(a),
                if self.tired(a) { " (tired)" } else { "" },
                sk.compress,
                sk.breaths,
                w[a],
            );
        }
        out
    }
}

fn arrow(from: Tile, to: Tile) -> char {
    match (
        i16::from(to.x) - i16::from(from.x),
        i16::from(to.y) - i16::from(from.y),
    ) {
        (1, 0) => '>',
        (-1, 0) => '<',
        (0, 1) => '^',
        _ => 'v',
    }
}
