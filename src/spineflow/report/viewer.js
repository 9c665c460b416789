/* spineflow cohort report: sortable tables and a small 3D mesh viewer.
   Everything it draws comes from the embedded JSON block #spineflow-data; strings are only
   ever inserted with textContent. WebGL when available, else a 2D-canvas painter's renderer. */
(function () {
  "use strict";
  var report = { rendered: 0, renderers: [], errors: [] };
  window.spineflowReport = report;

  // ---- sortable tables ----------------------------------------------------------------
  function cellValue(cell) {
    var v = cell.getAttribute("data-v");
    return v === null ? cell.textContent : v;
  }
  function sortTable(table, column, th) {
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    var descending = th.getAttribute("data-order") === "asc";
    var numeric = rows.every(function (r) {
      var v = cellValue(r.cells[column]);
      return v === "" || !isNaN(parseFloat(v));
    });
    rows.sort(function (a, b) {
      var x = cellValue(a.cells[column]), y = cellValue(b.cells[column]);
      var c;
      if (numeric) {
        var fx = x === "" ? -Infinity : parseFloat(x), fy = y === "" ? -Infinity : parseFloat(y);
        c = fx < fy ? -1 : fx > fy ? 1 : 0;
      } else {
        c = x < y ? -1 : x > y ? 1 : 0;
      }
      return descending ? -c : c;
    });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (h) { h.removeAttribute("data-order"); });
    th.setAttribute("data-order", descending ? "desc" : "asc");
    rows.forEach(function (r) { body.appendChild(r); });
  }
  Array.prototype.forEach.call(document.querySelectorAll("table.sortable"), function (table) {
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th, column) {
      th.addEventListener("click", function () { sortTable(table, column, th); });
    });
  });

  // ---- data -----------------------------------------------------------------------------
  var dataNode = document.getElementById("spineflow-data");
  if (!dataNode) { return; }
  var data = JSON.parse(dataNode.textContent);

  function decode(b64, Type) {
    var bin = atob(b64), bytes = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) { bytes[i] = bin.charCodeAt(i); }
    return new Type(bytes.buffer);
  }
  function decodeMesh(view, mesh) {
    if (mesh.decoded) { return mesh.decoded; }
    var q = decode(mesh.p, Uint16Array), n = q.length / 3, p = new Float32Array(q.length);
    for (var i = 0; i < n; i++) {
      for (var k = 0; k < 3; k++) { p[3 * i + k] = view.origin[k] + q[3 * i + k] * view.scale; }
    }
    var h8 = decode(mesh.h, Int8Array), h = new Float32Array(n);
    for (var j = 0; j < n; j++) { h[j] = h8[j] / 127 * view.h_limit; }
    mesh.decoded = { p: p, f: decode(mesh.f, mesh.fi === "u4" ? Uint32Array : Uint16Array), h: h, m: decode(mesh.m, Uint8Array) };
    return mesh.decoded;
  }

  // ---- colours ----------------------------------------------------------------------------
  var BONE = [0.86, 0.83, 0.76], DISC = [0.50, 0.64, 0.92];
  var ENDPLATE = [0.96, 0.45, 0.08], INTERFACE = [0.10, 0.72, 0.30];
  var FLAG = { ok: [0.45, 0.75, 0.45], warn: [0.95, 0.70, 0.15], fail: [0.88, 0.20, 0.18] };
  function diverging(t) {  // t in [-1, 1]: blue (concave) - white - red (convex)
    t = Math.max(-1, Math.min(1, t));
    if (t < 0) { return [1 + 0.85 * t, 1 + 0.6 * t, 1 + 0.05 * t]; }
    return [1 - 0.05 * t, 1 - 0.75 * t, 1 - 0.85 * t];
  }
  function vertexColour(mode, structure, mesh, i, hrange) {
    if (mode === "curvature") { return diverging(mesh.h[i] / hrange); }
    if (mode === "flag") { return FLAG[structure.flag] || FLAG.ok; }
    if (structure.kind === "vertebra") { return mesh.m[i] ? ENDPLATE : BONE; }
    return mesh.m[i] ? INTERFACE : DISC;
  }

  // ---- geometry: flat-shaded triangle soup per panel ----------------------------------
  function buildSoup(view, options) {
    var parts = [], total = 0;
    view.structures.forEach(function (s) {
      var mesh = s.variants[options.variant];
      if (!mesh) { return; }
      if (options.only && options.only !== s.name) { return; }
      if (!options.only && !options.kinds[s.kind]) { return; }
      var d = decodeMesh(view, mesh);
      parts.push([s, d]);
      total += d.f.length / 3;
    });
    var pos = new Float32Array(total * 9), nrm = new Float32Array(total * 9), col = new Float32Array(total * 9);
    var o = 0;
    parts.forEach(function (part) {
      var s = part[0], d = part[1], p = d.p, f = d.f;
      for (var t = 0; t < f.length; t += 3) {
        var a = 3 * f[t], b = 3 * f[t + 1], c = 3 * f[t + 2];
        var ux = p[b] - p[a], uy = p[b + 1] - p[a + 1], uz = p[b + 2] - p[a + 2];
        var vx = p[c] - p[a], vy = p[c + 1] - p[a + 1], vz = p[c + 2] - p[a + 2];
        var nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
        var len = Math.sqrt(nx * nx + ny * ny + nz * nz) || 1;
        var corners = [f[t], f[t + 1], f[t + 2]];
        for (var k = 0; k < 3; k++) {
          var vi = corners[k], rgb = vertexColour(options.mode, s, d, vi, options.hrange);
          pos[o] = p[3 * vi]; pos[o + 1] = p[3 * vi + 1]; pos[o + 2] = p[3 * vi + 2];
          nrm[o] = nx / len; nrm[o + 1] = ny / len; nrm[o + 2] = nz / len;
          col[o] = rgb[0]; col[o + 1] = rgb[1]; col[o + 2] = rgb[2];
          o += 3;
        }
      }
    });
    return { pos: pos, nrm: nrm, col: col, count: total * 3 };
  }
  function bounds(view, only) {
    var lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    view.structures.forEach(function (s) {
      if (only && s.name !== only) { return; }
      Object.keys(s.variants).forEach(function (v) {
        var p = decodeMesh(view, s.variants[v]).p;
        for (var i = 0; i < p.length; i += 3) {
          for (var k = 0; k < 3; k++) {
            if (p[i + k] < lo[k]) { lo[k] = p[i + k]; }
            if (p[i + k] > hi[k]) { hi[k] = p[i + k]; }
          }
        }
      });
    });
    if (!isFinite(lo[0])) { return { centre: [0, 0, 0], radius: 1 }; }
    var centre = [0, 1, 2].map(function (k) { return 0.5 * (lo[k] + hi[k]); });
    var radius = 0.5 * Math.sqrt([0, 1, 2].reduce(function (acc, k) { return acc + Math.pow(hi[k] - lo[k], 2); }, 0));
    return { centre: centre, radius: Math.max(radius, 1e-3) };
  }
  // world -> view rotation (rows: screen right, screen up, toward the viewer); world z is up.
  function rotation(yaw, pitch) {
    var cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
    var right = [cy, sy, 0], depth = [-sy, cy, 0], up = [0, 0, 1];
    var u = [0, 1, 2].map(function (k) { return cp * up[k] - sp * depth[k]; });
    var d = [0, 1, 2].map(function (k) { return sp * up[k] + cp * depth[k]; });
    return [right, u, [-d[0], -d[1], -d[2]]];
  }

  // ---- renderers ----------------------------------------------------------------------
  var VS = "attribute vec3 pos; attribute vec3 nrm; attribute vec3 col; uniform mat3 rot;" +
    "uniform vec3 centre; uniform vec3 sc; varying vec3 shade;" +
    "void main() { vec3 q = rot * (pos - centre); gl_Position = vec4(q.x * sc.x, q.y * sc.y, -q.z * sc.z, 1.0);" +
    "vec3 n = rot * nrm; shade = col * (0.3 + 0.7 * abs(n.z)); }";
  var FS = "precision mediump float; varying vec3 shade; void main() { gl_FragColor = vec4(shade, 1.0); }";

  function WebGLRenderer(canvas) {
    var gl = canvas.getContext("webgl", { preserveDrawingBuffer: true, antialias: true }) ||
      canvas.getContext("experimental-webgl", { preserveDrawingBuffer: true });
    if (!gl) { throw new Error("no WebGL"); }
    function shader(type, source) {
      var s = gl.createShader(type);
      gl.shaderSource(s, source); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) { throw new Error(gl.getShaderInfoLog(s)); }
      return s;
    }
    var program = gl.createProgram();
    gl.attachShader(program, shader(gl.VERTEX_SHADER, VS));
    gl.attachShader(program, shader(gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) { throw new Error(gl.getProgramInfoLog(program)); }
    var buffers = {};
    ["pos", "nrm", "col"].forEach(function (name) { buffers[name] = gl.createBuffer(); });
    var count = 0;
    this.kind = "webgl";
    this.setSoup = function (soup) {
      ["pos", "nrm", "col"].forEach(function (name) {
        gl.bindBuffer(gl.ARRAY_BUFFER, buffers[name]);
        gl.bufferData(gl.ARRAY_BUFFER, soup[name], gl.STATIC_DRAW);
      });
      count = soup.count;
    };
    this.draw = function (camera) {
      gl.viewport(0, 0, canvas.width, canvas.height);
      gl.clearColor(1, 1, 1, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      gl.useProgram(program);
      ["pos", "nrm", "col"].forEach(function (name) {
        var loc = gl.getAttribLocation(program, name);
        gl.bindBuffer(gl.ARRAY_BUFFER, buffers[name]);
        gl.enableVertexAttribArray(loc);
        gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 0, 0);
      });
      var r = camera.rot, flat = [];
      for (var col = 0; col < 3; col++) { for (var row = 0; row < 3; row++) { flat.push(r[row][col]); } }
      gl.uniformMatrix3fv(gl.getUniformLocation(program, "rot"), false, flat);
      gl.uniform3fv(gl.getUniformLocation(program, "centre"), camera.centre);
      gl.uniform3fv(gl.getUniformLocation(program, "sc"), camera.scale);
      gl.drawArrays(gl.TRIANGLES, 0, count);
      return gl.getError() === gl.NO_ERROR;
    };
  }

  function CanvasRenderer(canvas) {
    var ctx = canvas.getContext("2d"), soup = null;
    this.kind = "2d";
    this.setSoup = function (s) { soup = s; };
    this.draw = function (camera) {
      var w = canvas.width, h = canvas.height, r = camera.rot, c = camera.centre, sc = camera.scale;
      ctx.fillStyle = "#ffffff"; ctx.fillRect(0, 0, w, h);
      if (!soup) { return true; }
      var n = soup.count / 3, depth = new Float32Array(n), order = new Uint32Array(n);
      var sx = new Float32Array(soup.count), sy = new Float32Array(soup.count);
      for (var i = 0; i < soup.count; i++) {
        var x = soup.pos[3 * i] - c[0], y = soup.pos[3 * i + 1] - c[1], z = soup.pos[3 * i + 2] - c[2];
        sx[i] = (0.5 + 0.5 * sc[0] * (r[0][0] * x + r[0][1] * y + r[0][2] * z)) * w;
        sy[i] = (0.5 - 0.5 * sc[1] * (r[1][0] * x + r[1][1] * y + r[1][2] * z)) * h;
        if (i % 3 === 0) { depth[i / 3] = 0; }
        depth[(i / 3) | 0] += r[2][0] * x + r[2][1] * y + r[2][2] * z;
      }
      for (var t = 0; t < n; t++) { order[t] = t; }
      order.sort(function (a, b) { return depth[a] - depth[b]; });
      for (var k = 0; k < n; k++) {
        var f = order[k], v = 3 * f;
        var nz = Math.abs(r[2][0] * soup.nrm[3 * v] + r[2][1] * soup.nrm[3 * v + 1] + r[2][2] * soup.nrm[3 * v + 2]);
        var light = 0.3 + 0.7 * nz, rgb = [0, 1, 2].map(function (ch) {
          var mean = (soup.col[3 * v + ch] + soup.col[3 * v + 3 + ch] + soup.col[3 * v + 6 + ch]) / 3;
          return Math.round(255 * Math.min(1, mean * light));
        });
        ctx.fillStyle = "rgb(" + rgb[0] + "," + rgb[1] + "," + rgb[2] + ")";
        ctx.strokeStyle = ctx.fillStyle;
        ctx.beginPath();
        ctx.moveTo(sx[v], sy[v]); ctx.lineTo(sx[v + 1], sy[v + 1]); ctx.lineTo(sx[v + 2], sy[v + 2]);
        ctx.closePath(); ctx.fill(); ctx.stroke();
      }
      return true;
    };
  }

  function makeRenderer(canvas, forced) {
    if (forced !== "2d") {
      try { return new WebGLRenderer(canvas); } catch (e) { report.errors.push(String(e)); }
    }
    // A canvas that had a failed WebGL context cannot give a 2D one: replace it.
    var fresh = canvas.cloneNode(false);
    canvas.parentNode.replaceChild(fresh, canvas);
    return { renderer: new CanvasRenderer(fresh), canvas: fresh };
  }

  // ---- one subject section: two synchronised panels ------------------------------------
  function setupSection(section) {
    var view = data.views[parseInt(section.getAttribute("data-view"), 10)];
    if (!view) { return; }
    var forced = ((location.search + location.hash).indexOf("renderer=2d") >= 0) ? "2d" : null;
    var controls = {};
    Array.prototype.forEach.call(section.querySelectorAll("[data-control]"), function (el) {
      controls[el.getAttribute("data-control")] = el;
    });
    var camera = { yaw: -Math.PI / 2, pitch: 0.0, zoom: 1.0 };
    var panels = Array.prototype.map.call(section.querySelectorAll("canvas.view3d"), function (canvas) {
      var made = makeRenderer(canvas, forced), renderer = made.renderer || made;
      if (made.canvas) { canvas = made.canvas; }
      return { canvas: canvas, renderer: renderer, select: controls["variant-" + canvas.getAttribute("data-panel")] };
    });
    function options(panel) {
      return {
        variant: panel.select ? panel.select.value : "smoothed",
        mode: controls.colour ? controls.colour.value : "curvature",
        hrange: controls.hrange ? parseFloat(controls.hrange.value) : 0.5,
        only: controls.structure && controls.structure.value !== "all" ? controls.structure.value : null,
        kinds: {
          vertebra: !controls.vertebrae || controls.vertebrae.checked,
          disc: !controls.discs || controls.discs.checked
        }
      };
    }
    var frame = null;
    function rebuild() {
      var only = controls.structure && controls.structure.value !== "all" ? controls.structure.value : null;
      frame = bounds(view, only);
      panels.forEach(function (panel) {
        var soup = buildSoup(view, options(panel));
        panel.triangles = soup.count / 3;
        panel.renderer.setSoup(soup);
      });
      draw();
    }
    function draw() {
      panels.forEach(function (panel) {
        var canvas = panel.canvas, ratio = window.devicePixelRatio || 1;
        var w = Math.max(1, Math.round(canvas.clientWidth * ratio)), h = Math.max(1, Math.round(canvas.clientHeight * ratio));
        if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
        var s = camera.zoom / (frame.radius * 1.05);
        var cam = { rot: rotation(camera.yaw, camera.pitch), centre: frame.centre,
          scale: [s * Math.min(1, h / w), s * Math.min(1, w / h), 1 / (frame.radius * 1.5)] };
        var ok = panel.renderer.draw(cam);
        canvas.setAttribute("data-renderer", panel.renderer.kind);
        canvas.setAttribute("data-triangles", String(panel.triangles));
        canvas.setAttribute("data-drawn", ok ? "yes" : "error");
      });
      report.rendered = document.querySelectorAll("canvas.view3d[data-drawn=yes]").length;
      report.renderers = Array.prototype.map.call(document.querySelectorAll("canvas.view3d"), function (c) {
        return c.getAttribute("data-renderer");
      });
      document.documentElement.setAttribute("data-rendered-canvases", String(report.rendered));
    }
    Object.keys(controls).forEach(function (name) {
      controls[name].addEventListener("change", rebuild);
    });
    var drag = null;
    panels.forEach(function (panel) {
      var c = panel.canvas;
      c.addEventListener("pointerdown", function (e) { drag = [e.clientX, e.clientY]; c.setPointerCapture(e.pointerId); });
      c.addEventListener("pointermove", function (e) {
        if (!drag) { return; }
        camera.yaw -= (e.clientX - drag[0]) * 0.01;
        camera.pitch = Math.max(-1.55, Math.min(1.55, camera.pitch + (e.clientY - drag[1]) * 0.01));
        drag = [e.clientX, e.clientY];
        draw();
      });
      c.addEventListener("pointerup", function () { drag = null; });
      c.addEventListener("wheel", function (e) {
        e.preventDefault();
        camera.zoom = Math.max(0.2, Math.min(20, camera.zoom * Math.exp(-e.deltaY * 0.001)));
        draw();
      }, { passive: false });
      c.addEventListener("dblclick", function () { camera.yaw = -Math.PI / 2; camera.pitch = 0; camera.zoom = 1; draw(); });
    });
    Array.prototype.forEach.call(section.querySelectorAll("button[data-yaw]"), function (b) {
      b.addEventListener("click", function () {
        camera.yaw = parseFloat(b.getAttribute("data-yaw")); camera.pitch = 0; draw();
      });
    });
    rebuild();
  }

  Array.prototype.forEach.call(document.querySelectorAll("section.subject-view"), function (section) {
    try { setupSection(section); } catch (e) { report.errors.push(String(e)); }
  });
  document.documentElement.setAttribute("data-report-errors", String(report.errors.length));

  // Where each view sits in the page, for screenshots and tests (the page is not scrolled:
  // headless screenshots capture from the top of the document).
  function recordRects() {
    Array.prototype.forEach.call(document.querySelectorAll("canvas.view3d, section.subject-view"), function (c) {
      var r = c.getBoundingClientRect();
      c.setAttribute("data-viewport-rect", [r.left, r.top, r.width, r.height].map(Math.round).join(","));
    });
    document.documentElement.setAttribute("data-document-height", String(document.documentElement.scrollHeight));
  }
  recordRects();
  window.addEventListener("scroll", recordRects);
  window.addEventListener("resize", recordRects);
})();
