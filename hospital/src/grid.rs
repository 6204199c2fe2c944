//! The 6×6 grid, its stations and the breadth-first move (hospital.md §1, §3).
//!
//! Tiles are numbered `y * 6 + x` and sets of tiles are 36-bit masks in a `u64`, so
//! "which stations can agent i reach" is a flood fill of a few shifts, and the move itself
//! is a queue BFS over a fixed array: no allocation anywhere.

use std::fmt;

pub const WIDTH: u8 = 6;
pub const HEIGHT: u8 = 6;
pub const N_TILES: usize = (WIDTH as usize) * (HEIGHT as usize);
pub const N_STATIONS: usize = 6;

/// A grid coordinate, `y` pointing up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Tile {
    pub x: u8,
    pub y: u8,
}

impl Tile {
    pub const fn new(x: u8, y: u8) -> Self {
        Self { x, y }
    }

    pub(crate) const fn index(self) -> u8 {
        self.y * WIDTH + self.x
    }

    pub(crate) const fn from_index(i: u8) -> Self {
        Self {
            x: i % WIDTH,
            y: i / WIDTH,
        }
    }
}

impl fmt::Display for Tile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "({}, {})", self.x, self.y)
    }
}

/// The stations, in the spec's order (this order is the order of `move_to` actions and of
/// the `loc` / `at` observation groups).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Station {
    CartLeft = 0,
    CartRight = 1,
    Bed = 2,
    PatientLegs = 3,
    Table = 4,
    CartSmall = 5,
}

impl Station {
    pub const ALL: [Station; N_STATIONS] = [
        Station::CartLeft,
        Station::CartRight,
        Station::Bed,
        Station::PatientLegs,
        Station::Table,
        Station::CartSmall,
    ];

    pub const fn index(self) -> usize {
        self as usize
    }

    pub const fn tile(self) -> Tile {
        match self {
            Station::CartLeft => Tile::new(1, 3),
            Station::CartRight => Tile::new(2, 3),
            Station::Bed => Tile::new(2, 2),
            Station::PatientLegs => Tile::new(2, 1),
            Station::Table => Tile::new(5, 3),
            Station::CartSmall => Tile::new(5, 2),
        }
    }

    pub const fn name(self) -> &'static str {
        match self {
            Station::CartLeft => "cart_left",
            Station::CartRight => "cart_right",
            Station::Bed => "bed",
            Station::PatientLegs => "patient_legs",
            Station::Table => "table",
            Station::CartSmall => "cart_small",
        }
    }

    /// Two-letter code used by [`crate::Hospital::render`].
    pub const fn code(self) -> &'static str {
        match self {
            Station::CartLeft => "CL",
            Station::CartRight => "CR",
            Station::Bed => "BD",
            Station::PatientLegs => "LG",
            Station::Table => "TB",
            Station::CartSmall => "SM",
        }
    }
}

impl fmt::Display for Station {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

const fn bit(i: u8) -> u64 {
    1u64 << i
}

const ALL_TILES: u64 = (1u64 << N_TILES) - 1;

const STATION_MASK: u64 = {
    let mut m = 0u64;
    let mut k = 0;
    while k < N_STATIONS {
        m |= bit(Station::ALL[k].tile().index());
        k += 1;
    }
    m
};

/// Floor tiles: everything inside the grid that is not a station.
pub(crate) const FLOOR: u64 = ALL_TILES & !STATION_MASK;

const NO_TILE: u8 = u8::MAX;

/// Neighbours of each tile in the spec's BFS order: y−1, y+1, x+1, x−1 (`NO_TILE` where
/// the neighbour would be outside the grid).
const NEIGHBOURS: [[u8; 4]; N_TILES] = {
    let mut n = [[NO_TILE; 4]; N_TILES];
    let mut i = 0;
    while i < N_TILES {
        let t = Tile::from_index(i as u8);
        if t.y > 0 {
            n[i][0] = Tile::new(t.x, t.y - 1).index();
        }
        if t.y + 1 < HEIGHT {
            n[i][1] = Tile::new(t.x, t.y + 1).index();
        }
        if t.x + 1 < WIDTH {
            n[i][2] = Tile::new(t.x + 1, t.y).index();
        }
        if t.x > 0 {
            n[i][3] = Tile::new(t.x - 1, t.y).index();
        }
        i += 1;
    }
    n
};

/// Per station, the floor tiles next to it (4-neighbourhood), where an agent can face it.
pub(crate) const ADJACENT: [u64; N_STATIONS] = {
    let mut a = [0u64; N_STATIONS];
    let mut k = 0;
    while k < N_STATIONS {
        let s = Station::ALL[k].tile().index() as usize;
        let mut d = 0;
        while d < 4 {
            let nb = NEIGHBOURS[s][d];
            if nb != NO_TILE {
                a[k] |= bit(nb) & FLOOR;
            }
            d += 1;
        }
        k += 1;
    }
    a
};

/// Column masks used to stop horizontal shifts from wrapping to the next row.
const COL0: u64 = {
    let mut m = 0u64;
    let mut y = 0;
    while y < HEIGHT {
        m |= bit(Tile::new(0, y).index());
        y += 1;
    }
    m
};
const COL_LAST: u64 = COL0 << (WIDTH - 1);

/// Every tile reachable from `start` over free floor tiles (`FLOOR` minus `blocked`),
/// `start` included. Same set as the queue BFS of [`bfs_destination`] visits.
pub(crate) fn reachable(start: u8, blocked: u64) -> u64 {
    let free = FLOOR & !blocked;
    let mut r = bit(start);
    loop {
        let grown =
            (r | ((r << 1) & !COL0) | ((r >> 1) & !COL_LAST) | (r << WIDTH) | (r >> WIDTH)) & free;
        let next = grown | bit(start);
        if next == r {
            return r;
        }
        r = next;
    }
}

/// The tile a `move_to(target)` ends on: the first tile, in breadth-first order from
/// `start` (own tile first; neighbours y−1, y+1, x+1, x−1; only free floor tiles), that is
/// next to `target`. `None` when no such tile is reachable.
pub(crate) fn bfs_destination(start: u8, blocked: u64, target: Station) -> Option<u8> {
    let free = FLOOR & !blocked;
    let goal = ADJACENT[target.index()];
    let mut queue = [0u8; N_TILES];
    let (mut head, mut tail) = (0usize, 1usize);
    queue[0] = start;
    let mut visited = bit(start);
    while head < tail {
        let t = queue[head];
        head += 1;
        if goal & bit(t) != 0 {
            return Some(t);
        }
        for &nb in &NEIGHBOURS[t as usize] {
            if nb != NO_TILE && free & bit(nb) != 0 && visited & bit(nb) == 0 {
                visited |= bit(nb);
                queue[tail] = nb;
                tail += 1;
            }
        }
    }
    None
}

/// True when `tile` is next to `station`'s tile (used for facing arrows and invariants).
pub(crate) fn is_adjacent(tile: u8, station: Station) -> bool {
    ADJACENT[station.index()] & bit(tile) != 0
}

pub(crate) fn tile_bit(t: u8) -> u64 {
    bit(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(x: u8, y: u8) -> u8 {
        Tile::new(x, y).index()
    }

    #[test]
    fn adjacent_tiles_match_the_map() {
        // Worked out from §1: each station's 4-neighbours that are floor tiles.
        let expect = |tiles: &[(u8, u8)]| tiles.iter().fold(0u64, |m, &(x, y)| m | bit(t(x, y)));
        assert_eq!(ADJACENT[0], expect(&[(1, 2), (1, 4), (0, 3)]));
        assert_eq!(ADJACENT[1], expect(&[(2, 4), (3, 3)]));
        assert_eq!(ADJACENT[2], expect(&[(1, 2), (3, 2)]));
        assert_eq!(ADJACENT[3], expect(&[(2, 0), (3, 1), (1, 1)]));
        assert_eq!(ADJACENT[4], expect(&[(5, 4), (4, 3)]));
        assert_eq!(ADJACENT[5], expect(&[(5, 1), (4, 2)]));
        assert_eq!(FLOOR.count_ones(), 30);
    }

    #[test]
    fn flood_fill_does_not_wrap_rows() {
        // Boxed in at (0,3) by blockers on (0,2) and (0,4); (1,3) is cart_left, and the
        // tile "to the left" of x = 0 must not wrap to (5,2).
        let blocked = bit(t(0, 2)) | bit(t(0, 4));
        assert_eq!(reachable(t(0, 3), blocked), bit(t(0, 3)));
        // Nothing blocked: every floor tile is reachable (the floor is connected).
        assert_eq!(reachable(t(0, 3), 0), FLOOR);
    }

    #[test]
    fn bfs_destination_worked_examples() {
        // From (0,3) with (0,4) blocked, the only way out is (0,2); going round the
        // bottom, cart_right is first reached at (3,3) (queue order worked out by hand in
        // sim.rs, `move_through_the_only_corridor_and_blocked_in_it`).
        assert_eq!(
            bfs_destination(t(0, 3), bit(t(0, 4)), Station::CartRight),
            Some(t(3, 3))
        );
        // Unblocked the top route wins: (2,4).
        assert_eq!(
            bfs_destination(t(0, 3), 0, Station::CartRight),
            Some(t(2, 4))
        );
        // Own tile counts.
        assert_eq!(
            bfs_destination(t(1, 2), 0, Station::CartLeft),
            Some(t(1, 2))
        );
        // Both bed tiles blocked: unreachable.
        assert_eq!(
            bfs_destination(t(4, 3), bit(t(1, 2)) | bit(t(3, 2)), Station::Bed),
            None
        );
    }
}
