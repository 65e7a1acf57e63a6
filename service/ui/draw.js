// Draws one /v1/match answer on a canvas: both images side by side (gray, dimmed, so that
// everything in colour is drawn), the point matches as lines (green inliers, red outliers,
// yellow without an inlier mask), each area pair as one box in each image in its own colour
// (solid: kept by the fusion, dotted: matched but not kept) and, when the answer lists them,
// the proposals screened out before matching as dashed gray boxes. The same conventions as
// a2pm.viz.draw_match (the CLI's picture).
"use strict";

const A2PMDraw = (() => {
  // Okabe-Ito, as a2pm.viz.AREA_COLOURS
  const AREA_COLOURS = ["rgb(0,114,178)", "rgb(0,158,115)", "rgb(230,159,0)", "rgb(213,94,0)",
                        "rgb(204,121,167)", "rgb(86,180,233)", "rgb(240,228,66)"];
  const INLIER = "rgb(40,220,40)", OUTLIER = "rgb(230,30,30)", UNKNOWN = "rgb(240,228,66)";
  const SCREENED = "rgb(190,190,190)";

  function areaColour(k) { return AREA_COLOURS[k % AREA_COLOURS.length]; }

  // the inlier mask of the pose, or null when the answer has none of the matches' length
  function inlierMask(answer) {
    const mask = answer.pose && answer.pose.inlier_mask;
    const n = answer.matches ? answer.matches.count : 0;
    return Array.isArray(mask) && mask.length === n ? mask : null;
  }

  // indices 0..n-1 of the matches shown: filtered by kind, then at most `max` of them spread
  // evenly over the rest (as a2pm.viz thins them)
  function chosen(answer, max, showInliers, showOutliers) {
    const mask = inlierMask(answer);
    const all = [];
    for (let i = 0; i < answer.matches.count; i++) {
      if (mask === null || (mask[i] ? showInliers : showOutliers)) all.push(i);
    }
    if (max >= all.length) return all;
    if (max <= 0) return [];
    const out = new Set();
    for (let j = 0; j < max; j++) {
      out.add(all[max === 1 ? 0 : Math.round(j * (all.length - 1) / (max - 1))]);
    }
    return [...out];
  }

  // the layout: one scale for both images, image 1 right of image 0
  function layout(answer, width) {
    const w0 = answer.image0.width, h0 = answer.image0.height;
    const w1 = answer.image1.width, h1 = answer.image1.height;
    const s = Math.min(2, width / (w0 + w1));
    return {s, dx: w0 * s, width: (w0 + w1) * s, height: Math.max(h0, h1) * s,
            sizes: [[w0, h0], [w1, h1]]};
  }

  // pixel-centre convention of the API: the image spans [-0.5, W - 0.5]
  function px(v, s) { return (v + 0.5) * s; }

  function panel(ctx, img, x, w, h, label) {
    ctx.fillStyle = "#333";
    ctx.fillRect(x, 0, w, h);
    if (img) {
      ctx.save();
      ctx.filter = "grayscale(1) brightness(0.6)";
      ctx.drawImage(img, x, 0, w, h);
      ctx.restore();
    } else {
      ctx.fillStyle = "#bbb";
      ctx.font = "13px sans-serif";
      ctx.fillText(label, x + 8, 20);
    }
  }

  function box(ctx, b, s, x0, colour, width, dash) {
    ctx.save();
    ctx.strokeStyle = colour;
    ctx.lineWidth = width;
    ctx.setLineDash(dash);
    const x = px(b[0], s) + x0, y = px(b[1], s);
    ctx.strokeRect(x, y, px(b[2], s) + x0 - x, px(b[3], s) - y);
    ctx.restore();
  }

  function tag(ctx, text, b, s, x0, colour) {
    ctx.save();
    ctx.font = "bold 12px sans-serif";
    const x = Math.max(0, px(b[0], s) + x0), y = Math.max(0, px(b[1], s));
    const w = ctx.measureText(text).width + 6;
    ctx.fillStyle = colour;
    ctx.fillRect(x, y, w, 16);
    ctx.fillStyle = "#000";
    ctx.fillText(text, x + 3, y + 12);
    ctx.restore();
  }

  // draws `answer` with `images` ([img0, img1], an entry null when its pixels are not in the
  // page) into `canvas`, `width` CSS pixels wide; answers what was drawn
  function draw(canvas, answer, images, width, view) {
    const L = layout(answer, width);
    const dpr = window.devicePixelRatio || 1;
    canvas.style.width = `${L.width}px`;
    canvas.style.height = `${L.height}px`;
    canvas.width = Math.max(1, Math.round(L.width * dpr));
    canvas.height = Math.max(1, Math.round(L.height * dpr));
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = "#181818";
    ctx.fillRect(0, 0, L.width, L.height);
    for (const side of [0, 1]) {
      const [w, h] = L.sizes[side];
      panel(ctx, images[side], side ? L.dx : 0, w * L.s, h * L.s,
            `image ${side}: ${w} x ${h} (its pixels are not in this page)`);
    }
    const areas = view.areas ? (answer.areas || []) : [];
    const screened = view.areas ? (answer.screened_out || []) : [];
    for (const r of screened) {  // under the matched pairs
      box(ctx, r.box0, L.s, 0, SCREENED, 1.5, [8, 6]);
      box(ctx, r.box1, L.s, L.dx, SCREENED, 1.5, [8, 6]);
    }
    const mask = inlierMask(answer);
    const idx = chosen(answer, view.max, view.inliers, view.outliers);
    const p0 = answer.matches.points0, p1 = answer.matches.points1;
    ctx.lineWidth = 1;
    for (const i of idx) {
      const colour = mask === null ? UNKNOWN : (mask[i] ? INLIER : OUTLIER);
      const a = [px(p0[i][0], L.s), px(p0[i][1], L.s)];
      const b = [px(p1[i][0], L.s) + L.dx, px(p1[i][1], L.s)];
      ctx.strokeStyle = colour;
      ctx.fillStyle = colour;
      ctx.beginPath();
      ctx.moveTo(a[0], a[1]);
      ctx.lineTo(b[0], b[1]);
      ctx.stroke();
      for (const [x, y] of [a, b]) {
        ctx.beginPath();
        ctx.arc(x, y, 2, 0, 2 * Math.PI);
        ctx.fill();
      }
    }
    areas.forEach((r, k) => {  // on top, so that the lines do not hide them
      const colour = areaColour(k), dash = r.kept ? [] : [3, 4], lw = r.kept ? 3 : 2.5;
      box(ctx, r.box0, L.s, 0, colour, lw, dash);
      box(ctx, r.box1, L.s, L.dx, colour, lw, dash);
      tag(ctx, String(k + 1), r.box0, L.s, 0, colour);
      tag(ctx, String(k + 1), r.box1, L.s, L.dx, colour);
    });
    return {drawn: idx.length, areaBoxes: areas.length, screened: screened.length,
            scale: L.s, dx: L.dx};
  }

  return {draw, areaColour, inlierMask, AREA_COLOURS, INLIER, OUTLIER, UNKNOWN, SCREENED};
})();
