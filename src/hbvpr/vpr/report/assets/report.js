// hbvpr report: renders the rows of data.js (window.HBVPR_REPORT) a page at a time; filters; no network.
// Every text from the data goes through textContent/setAttribute (never innerHTML), so file names stay text.
// After each page is drawn and its images have loaded (or failed), <body> gets data-images (images waited
// for: those on and near the screen, or every one with index.html#all), data-images-total, data-images-broken (images
// that did not decode), data-rendered-rows and data-ready-ms
// (performance.now() at that moment: milliseconds since the page began to load); data-rows-drawn-ms is
// the moment the rows were in the DOM (before their images loaded).
(function () {
  "use strict";
  var R = window.HBVPR_REPORT;
  // index.html#all,wrong,method=NAME: "all" loads every image of a page at once (default: lazily, those on
  // screen first), "wrong" starts with the wrong-only filter, "method=NAME" with that method
  var HASH = [];
  try { HASH = decodeURIComponent(window.location.hash.slice(1)).split(","); } catch (e) { HASH = []; }
  var EAGER = HASH.indexOf("all") >= 0;
  var state = { page: 0, wrongOnly: HASH.indexOf("wrong") >= 0, method: "all" };
  HASH.forEach(function (h) { if (h.indexOf("method=") === 0) state.method = h.slice(7); });

  function el(tag, cls, text) {
    var e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined && text !== null) e.textContent = String(text);
    return e;
  }

  function thumb(href, caption, ok) {
    var f = el("figure", "thumb" + (ok === true ? " ok" : ok === false ? " bad" : ""));
    if (href) {
      var img = el("img");
      img.setAttribute("data-src", href);  // src set by showImages: on screen (or near it) only
      img.setAttribute("alt", caption);
      img.setAttribute("title", caption);
      f.appendChild(img);
    } else {
      f.appendChild(el("span", "noimg", "no image"));
    }
    f.appendChild(el("figcaption", null, caption));
    return f;
  }

  function mark(tr, correct) {
    var td = el("td", "mark");
    if (correct === true || correct === false) {
      tr.setAttribute("data-correct", correct ? "true" : "false");
      td.className += correct ? " ok" : " bad";
      td.textContent = correct ? "\u2713" : "\u2717";
      td.setAttribute("title", correct ? "correct" : "wrong");
    }
    return td;
  }

  function fmt(v) { return v === null ? "n/a" : Number(v).toFixed(4); }

  function queryRow(r) {
    // r = [run, query_index, name, href, correct, hits [[ref, score, ok], ...], gt [ref, n_correct] | null]
    var run = R.runs[r[0]], tr = el("tr", "query");
    tr.setAttribute("data-query-index", String(r[1]));
    tr.setAttribute("data-method", run.label);
    tr.appendChild(el("td", "muted", String(r[1])));
    var tq = el("td"); tq.appendChild(thumb(r[3], r[2], null)); tr.appendChild(tq);
    tr.appendChild(mark(tr, r[4]));
    var th = el("td", "hits");
    r[5].forEach(function (h, i) {
      var ref = run.refs[String(h[0])];
      th.appendChild(thumb(ref[1], (i + 1) + ". " + ref[0] + " (" + fmt(h[1]) + ")", h[2]));
    });
    tr.appendChild(th);
    var tg = el("td");
    if (r[6]) {
      var g = run.refs[String(r[6][0])];
      tg.appendChild(thumb(g[1], g[0] + " (" + r[6][1] + " correct)", null));
    } else {
      tg.appendChild(el("span", "muted", run.gt ? "no correct reference" : "no ground truth"));
    }
    tr.appendChild(tg);
    if (R.runs.length > 1) tr.appendChild(el("td", "muted", run.label));
    return tr;
  }

  function eventRow(r) {
    // r = [frame, name, href, score, place, correct | null, single_score]
    var p = R.places[String(r[4])], tr = el("tr", "event");
    tr.setAttribute("data-frame-index", String(r[0]));
    tr.appendChild(el("td", "muted", String(r[0])));
    var tq = el("td"); tq.appendChild(thumb(r[2], r[1], null)); tr.appendChild(tq);
    tr.appendChild(mark(tr, r[5]));
    var tp = el("td"); tp.appendChild(thumb(p[1], "place " + r[4] + ": " + p[0], r[5])); tr.appendChild(tp);
    tr.appendChild(el("td", null, fmt(r[3])));
    return tr;
  }

  function selected() {
    return R.rows.filter(function (r) {
      var correct = R.kind === "loop" ? r[5] : r[4];
      if (state.wrongOnly && correct !== false) return false;
      if (R.kind !== "loop" && state.method !== "all" && R.runs[r[0]].label !== state.method) return false;
      return true;
    });
  }

  var MARGIN_PX = 800;
  var observer = null;

  function load(img) {
    if (!img.getAttribute("src")) img.setAttribute("src", img.getAttribute("data-src"));
  }

  function showImages() {
    // the images on screen (and MARGIN_PX around it) now, the others when they scroll near; #all: every one
    var waiting = Array.prototype.slice.call(document.querySelectorAll("img[data-src]:not([src])"));
    if (!EAGER && !observer && "IntersectionObserver" in window) {
      observer = new IntersectionObserver(function (entries) {
        entries.forEach(function (e) { if (e.isIntersecting) { load(e.target); observer.unobserve(e.target); } });
      }, { rootMargin: MARGIN_PX + "px" });
    }
    var bottom = window.innerHeight + MARGIN_PX;
    // every position first, then the src changes: setting a src between two reads would force a new layout
    var near = waiting.map(function (img) {
      if (EAGER || !observer) return true;
      var r = img.getBoundingClientRect();
      return r.top <= bottom && r.bottom >= -MARGIN_PX;
    });
    waiting.forEach(function (img, i) { if (near[i]) load(img); else observer.observe(img); });
  }

  function waitForImages() {
    var all = Array.prototype.slice.call(document.images);
    var imgs = all.filter(function (img) { return img.getAttribute("src"); });
    var pending = imgs.map(function (img) {
      return img.complete ? Promise.resolve() : new Promise(function (done) {
        img.addEventListener("load", done); img.addEventListener("error", done);
      });
    });
    Promise.all(pending).then(function () {
      var broken = imgs.filter(function (img) { return !img.naturalWidth; }).length;
      var b = document.body;
      b.setAttribute("data-images", String(imgs.length));
      b.setAttribute("data-images-total", String(all.length));
      b.setAttribute("data-images-broken", String(broken));
      b.setAttribute("data-rendered-rows", String(document.querySelectorAll("#rows > tr").length));
      b.setAttribute("data-ready-ms", performance.now().toFixed(1));
    });
  }

  function render() {
    var rows = selected(), size = R.pageSize, pages = Math.max(1, Math.ceil(rows.length / size));
    state.page = Math.min(state.page, pages - 1);
    var body = document.getElementById("rows");
    if (observer) observer.disconnect();
    while (body.firstChild) body.removeChild(body.firstChild);
    var frag = document.createDocumentFragment();
    rows.slice(state.page * size, (state.page + 1) * size).forEach(function (r) {
      frag.appendChild(R.kind === "loop" ? eventRow(r) : queryRow(r));
    });
    body.appendChild(frag);
    var first = rows.length ? state.page * size + 1 : 0;
    document.getElementById("pageinfo").textContent = "page " + (state.page + 1) + " of " + pages + ": rows " +
      first + "-" + Math.min(rows.length, (state.page + 1) * size) + " of " + rows.length +
      (rows.length !== R.rows.length ? " (filtered from " + R.rows.length + ")" : "");
    document.getElementById("prev").disabled = state.page === 0;
    document.getElementById("next").disabled = state.page >= pages - 1;
    ["data-images", "data-images-broken", "data-ready-ms"].forEach(function (a) { document.body.removeAttribute(a); });
    document.body.setAttribute("data-rows-drawn-ms", performance.now().toFixed(1));
    showImages();
    waitForImages();
  }

  function setUp() {
    var wrong = document.getElementById("wrong-only");
    wrong.checked = state.wrongOnly && !wrong.disabled;
    state.wrongOnly = wrong.checked;
    wrong.addEventListener("change", function () { state.wrongOnly = wrong.checked; state.page = 0; render(); });
    var method = document.getElementById("method");
    if (!method) state.method = "all";
    if (method) {
      method.value = state.method;
      state.method = method.value || "all";
      method.addEventListener("change", function () { state.method = method.value; state.page = 0; render(); });
    }
    document.getElementById("prev").addEventListener("click", function () { state.page -= 1; render(); });
    document.getElementById("next").addEventListener("click", function () { state.page += 1; render(); });
    render();
  }

  setUp();
})();
