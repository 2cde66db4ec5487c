// Click a header to sort its table; click again to reverse. A cell sorts by its
// data-value if it has one, else by the numbers in its text, compared in order
// when it starts with one ("0, 0, 140" as a vector; "+-10" and "\u00b110" as 10;
// "< 0.001" as 0.001; a typographic minus as a minus), else as text. Cells without a number sort
// after those with one, whichever the direction, so "-" never leads a column.
(function () {
  var NUMBER = /[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?/g;
  var LEADS = /^[\s<>~(]*[-+]?\.?\d/;
  function key(cell) {
    var text = cell.dataset.value !== undefined ? cell.dataset.value : cell.textContent.trim();
    var clean = text.replace(/\u2212/g, "-").replace(/\+-|\u00b1/g, " ").replace(/\u00d710\^?/g, "e");
    // A cell is a number when it starts with one ("delta12x" is a name, not 12).
    var found = LEADS.test(clean) ? clean.match(NUMBER) : null;
    if (!found) return { nums: null, text: text };
    return { nums: found.map(Number), text: text };
  }
  function compare(a, b) {
    if (a.nums && b.nums) {
      for (var i = 0; i < Math.min(a.nums.length, b.nums.length); i++) {
        if (a.nums[i] !== b.nums[i]) return a.nums[i] - b.nums[i];
      }
      return a.nums.length - b.nums.length;
    }
    return a.text.localeCompare(b.text);
  }
  document.querySelectorAll("table.sortable").forEach(function (table) {
    table.querySelectorAll("th").forEach(function (th, col) {
      th.addEventListener("click", function () {
        var body = table.tBodies[0];
        var rows = Array.prototype.slice.call(body.rows);
        var asc = th.dataset.order !== "asc";
        table.querySelectorAll("th").forEach(function (h) { delete h.dataset.order; });
        th.dataset.order = asc ? "asc" : "desc";
        var keyed = rows.map(function (r, i) { return { row: r, k: key(r.cells[col]), i: i }; });
        keyed.sort(function (a, b) {
          var an = a.k.nums !== null, bn = b.k.nums !== null;
          if (an !== bn) return an ? -1 : 1;
          var c = compare(a.k, b.k);
          return (asc ? c : -c) || a.i - b.i;
        });
        keyed.forEach(function (e) { body.appendChild(e.row); });
      });
    });
  });
})();
