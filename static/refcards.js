// PIPG expert console: a reference card per scan plane (plain JS, no build step).
//
// Two schematics, drawn as SVG, for the expert who checks a target before approving it:
//   - the view to expect: the structures the ultrasound image shows when the probe is right, in the
//     image's own layout (sector apex at the top, the probe's side);
//   - the marker convention: where the probe sits on the chest and where its orientation marker points,
//     as a clock position (12 cephalad, 3 the patient's left, as the operator faces the chest).
// Schematics, not images: they say what to look for, not what a given patient looks like. The words
// for each plane (GET /api/spec: marker, expected_view) are the service's; the drawings are here.
"use strict";

(function () {
  const W = 200, H = 150, APEX = [100, 6], R = 138, HALF = (40 * Math.PI) / 180;

  // Structures: [kind, ...]. "e": ellipse cx cy rx ry label [dark]; "p": path d label lx ly [dark];
  // "l": a bright line d (pleura, valve); "t": a label alone x y text. Coordinates in the 200 x 150 view,
  // the sector's apex at the top centre.
  const VIEWS = {
    plax: {
      screen: "right",
      shapes: [
        ["p", "M40 40 Q100 30 170 44 L170 56 Q100 44 40 54 Z", "RV", 108, 46],
        ["l", "M35 60 Q100 50 120 62"],
        ["e", 78, 82, 42, 18, "LV", true],
        ["e", 150, 70, 18, 11, "Ao"],
        ["l", "M124 78 L132 92"],
        ["e", 150, 100, 22, 14, "LA", true],
        ["e", 156, 128, 7, 6, "DAo"],
      ],
    },
    psax: {
      screen: "right",
      shapes: [
        ["p", "M52 50 Q100 20 150 52 Q100 38 52 60 Z", "RV", 100, 42],
        ["e", 102, 92, 34, 30, "LV", true],
        ["e", 88, 108, 5, 4, ""],
        ["e", 118, 108, 5, 4, ""],
        ["t", 103, 128, "papillary muscles"],
      ],
    },
    a4c: {
      screen: "right",
      shapes: [
        ["p", "M100 18 Q66 40 62 84 L98 84 Z", "RV", 84, 64, true],
        ["p", "M104 18 Q140 40 146 84 L106 84 Z", "LV", 124, 64, true],
        ["l", "M58 86 L98 86 M106 86 L148 86"],
        ["e", 78, 112, 20, 16, "RA", true],
        ["e", 126, 112, 20, 16, "LA", true],
        ["l", "M102 20 L102 128"],
      ],
    },
    sc4c: {
      screen: "right",
      shapes: [
        ["p", "M20 20 Q100 60 180 20 L175 50 Q100 80 25 50 Z", "liver", 100, 40],
        ["p", "M40 70 Q90 60 150 80 L140 92 Q90 78 48 84 Z", "RV", 96, 78, true],
        ["e", 128, 108, 26, 13, "LV", true],
        ["e", 64, 108, 18, 13, "RA", true],
        ["e", 98, 126, 16, 10, "LA", true],
      ],
    },
    sc_ivc: {
      screen: "left",
      shapes: [
        ["p", "M14 24 Q100 60 186 24 L182 96 Q100 110 18 96 Z", "liver", 140, 60],
        ["p", "M30 92 L150 92 L150 104 L30 104 Z", "IVC", 96, 100, true],
        ["p", "M26 88 Q14 98 26 112 L38 104 L38 92 Z", "RA", 24, 124, true],
        ["p", "M84 92 L70 62 L78 60 L92 92 Z", "hepatic v.", 60, 56, true],
        ["t", 22, 140, "◀ cephalad"],
      ],
    },
    ssn: {
      screen: "right",
      shapes: [
        ["p", "M40 96 Q100 30 160 96 L146 100 Q100 50 54 100 Z", "arch", 100, 62],
        ["l", "M72 58 L60 30 M100 48 L100 20 M128 58 L140 30"],
        ["e", 100, 118, 14, 10, "RPA", true],
        ["t", 100, 16, "branches"],
      ],
    },
    lung_anterior: {
      screen: "left",
      shapes: [
        ["e", 58, 42, 14, 8, "rib"],
        ["e", 142, 42, 14, 8, "rib"],
        ["p", "M46 50 L70 50 L76 148 L40 148 Z", "", 0, 0, true],
        ["p", "M130 50 L154 50 L160 148 L124 148 Z", "", 0, 0, true],
        ["l", "M70 54 L130 54"],
        ["t", 100, 50, "pleura"],
        ["l", "M72 84 L128 84 M74 112 L126 112"],
        ["t", 100, 98, "A-lines"],
        ["t", 22, 140, "◀ cephalad"],
      ],
    },
    lung_base: {
      screen: "left",
      shapes: [
        ["l", "M24 62 L100 62"],
        ["t", 58, 56, "pleura (sliding)"],
        ["p", "M100 40 Q140 70 180 120 L184 140 L100 140 Z", "liver / spleen", 146, 118, true],
        ["l", "M100 40 Q140 70 180 120"],
        ["t", 150, 76, "diaphragm"],
        ["t", 22, 140, "◀ cephalad"],
      ],
    },
  };
  const VIEW_OF = {
    plax: "plax", psax: "psax", a4c: "a4c", sc4c: "sc4c", sc_ivc: "sc_ivc", ssn: "ssn",
    lung_r_ant_upper: "lung_anterior", lung_r_ant_lower: "lung_anterior",
    lung_l_ant_upper: "lung_anterior", lung_l_ant_lower: "lung_anterior",
    lung_r_lat: "lung_base", lung_l_lat: "lung_base", lung_r_cpa: "lung_base", lung_l_cpa: "lung_base",
  };
  // Where each window lies on the chest, as the operator faces it (the patient's right on the left), in the
  // chest drawing's 120 x 150 view.
  const SITE = {
    plax: [68, 60], psax: [68, 60], a4c: [84, 84], sc4c: [60, 104], sc_ivc: [60, 104], ssn: [60, 22],
    lung_r_ant_upper: [40, 44], lung_r_ant_lower: [36, 82], lung_l_ant_upper: [80, 44], lung_l_ant_lower: [84, 82],
    lung_r_lat: [14, 92], lung_l_lat: [106, 92], lung_r_cpa: [12, 104], lung_l_cpa: [108, 104],
  };

  const esc = (s) => String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c]));

  function sectorPath() {
    const [ax, ay] = APEX;
    const l = [ax - R * Math.sin(HALF), ay + R * Math.cos(HALF)];
    const r = [ax + R * Math.sin(HALF), ay + R * Math.cos(HALF)];
    return `M${ax} ${ay} L${l[0].toFixed(1)} ${l[1].toFixed(1)} A${R} ${R} 0 0 0 ${r[0].toFixed(1)} ${r[1].toFixed(1)} Z`;
  }

  function shape(s) {
    const [kind, ...a] = s;
    const fill = (dark) => (dark ? "#0b0b0b" : "#9a9a9a");
    if (kind === "e") {
      const [cx, cy, rx, ry, label, dark] = a;
      return `<ellipse cx="${cx}" cy="${cy}" rx="${rx}" ry="${ry}" fill="${fill(dark)}" stroke="#d8d8d8" stroke-width="1.2"/>` +
        (label ? `<text x="${cx}" y="${cy + 3}" class="rc-label">${esc(label)}</text>` : "");
    }
    if (kind === "p") {
      const [d, label, lx, ly, dark] = a;
      return `<path d="${d}" fill="${fill(dark)}" stroke="#d8d8d8" stroke-width="1"/>` +
        (label ? `<text x="${lx}" y="${ly}" class="rc-label">${esc(label)}</text>` : "");
    }
    if (kind === "l") return `<path d="${a[0]}" fill="none" stroke="#f4f4f4" stroke-width="2.2"/>`;
    if (kind === "t") return `<text x="${a[0]}" y="${a[1]}" class="rc-label rc-note">${esc(a[2])}</text>`;
    return "";
  }

  // The expected image: the sector, its structures, and the screen's marker dot on its side.
  function viewSvg(plane) {
    const v = VIEWS[VIEW_OF[plane]];
    if (!v) return "";
    const clip = `rc-clip-${plane}`;
    const dot = v.screen === "right" ? [W - 12, 10] : [12, 10];
    return `<svg class="rc-view" viewBox="0 0 ${W} ${H}" role="img" aria-label="expected view of ${esc(plane)}">
      <defs><clipPath id="${clip}"><path d="${sectorPath()}"/></clipPath></defs>
      <rect width="${W}" height="${H}" fill="#111"/>
      <path d="${sectorPath()}" fill="#3a3a3a"/>
      <g clip-path="url(#${clip})">${v.shapes.map(shape).join("")}</g>
      <circle cx="${dot[0]}" cy="${dot[1]}" r="4" fill="#e628a0"><title>the screen's marker side</title></circle>
    </svg>`;
  }

  // The marker convention: the chest, the probe at its window, the marker's direction as a clock hand.
  function markerSvg(plane, clock) {
    const site = SITE[plane];
    if (!site || !clock) return "";
    const [h, m] = clock.split(":").map(Number);
    const angle = (((h % 12) + m / 60) / 12) * 2 * Math.PI; // 0 at 12 o'clock, clockwise
    // As the operator faces the chest the patient's left is on the right: 3 o'clock points right.
    const dx = Math.sin(angle), dy = -Math.cos(angle);
    const [x, y] = site, len = 20;
    const tip = [x + len * dx, y + len * dy];
    return `<svg class="rc-marker" viewBox="0 0 120 150" role="img" aria-label="marker at ${esc(clock)}">
      <path d="M30 8 Q60 2 90 8 L112 30 L108 140 L12 140 L8 30 Z" fill="#f1ddd0" stroke="#b89a88"/>
      <path d="M60 14 L60 98" stroke="#1c3478" stroke-width="3"/>
      <path d="M30 12 L56 16 M90 12 L64 16" stroke="#1c3478" stroke-width="2.5"/>
      <text x="60" y="148" class="rc-note" text-anchor="middle">R ◀ patient ▶ L</text>
      <rect x="${x - 5}" y="${y - 3}" width="10" height="6" rx="2" fill="#f5a623" stroke="#7a5200"
        transform="rotate(${((angle * 180) / Math.PI).toFixed(1)} ${x} ${y})"/>
      <line x1="${x}" y1="${y}" x2="${tip[0].toFixed(1)}" y2="${tip[1].toFixed(1)}" stroke="#e628a0" stroke-width="2.5"/>
      <circle cx="${tip[0].toFixed(1)}" cy="${tip[1].toFixed(1)}" r="3.5" fill="#e628a0"/>
      <text x="60" y="130" class="rc-clock" text-anchor="middle">marker ${esc(clock)}</text>
    </svg>`;
  }

  window.pipgReferenceCard = function (plane, markerText) {
    const clock = ((markerText || "").match(/\((\d{1,2}:\d\d)\)/) || [])[1];
    const view = viewSvg(plane);
    if (!view) return "";
    const screen = VIEWS[VIEW_OF[plane]].screen;
    const convention = screen === "right" ? "cardiac convention: the marker on the screen's right"
      : "radiology convention: the marker (cephalad) on the screen's left";
    return `<figure class="refcard" data-plane="${esc(plane)}">
      <div class="refcard-images">${view}${markerSvg(plane, clock)}</div>
      <figcaption>Reference: the expected view (schematic; ${convention}) and the probe's marker on the chest.</figcaption>
    </figure>`;
  };
})();
