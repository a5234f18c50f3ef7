"""Per-epoch line plots for model/train.py, drawn with pillow (already a requirement)."""

from PIL import Image, ImageDraw

COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207)]
W, H, LEFT, RIGHT, TOP, BOTTOM = 640, 400, 64, 16, 36, 48


def line_plot(path, title, x_label, series):
    """series: list of (label, xs, ys, band) with band None or a list of (low, high) drawn as a
    shaded range around the line (e.g. mean -/+ std)."""
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img, "RGBA")
    values = [v for _, _, ys, band in series for v in ys + [b for pair in (band or []) for b in pair]]
    xs_all = [x for _, xs, _, _ in series for x in xs]
    lo, hi = min(values), max(values)
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 0.05 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    x0, x1 = min(xs_all), max(max(xs_all), min(xs_all) + 1)

    def px(x, y):
        return (LEFT + (x - x0) / (x1 - x0) * (W - LEFT - RIGHT), TOP + (hi - y) / (hi - lo) * (H - TOP - BOTTOM))

    d.rectangle([LEFT, TOP, W - RIGHT, H - BOTTOM], outline="black")
    for i in range(6):
        y = lo + (hi - lo) * i / 5
        _, yy = px(x0, y)
        d.line([LEFT - 4, yy, LEFT, yy], fill="black")
        d.text((4, yy - 6), f"{y:.3g}", fill="black")
    for x in range(int(x0), int(x1) + 1):
        xx, _ = px(x, lo)
        d.line([xx, H - BOTTOM, xx, H - BOTTOM + 4], fill="black")
        d.text((xx - 3, H - BOTTOM + 6), str(x), fill="black")
    d.text((W // 2 - 20, H - 18), x_label, fill="black")
    d.text((LEFT, 10), title, fill="black")
    for i, (label, xs, ys, band) in enumerate(series):
        c = COLOURS[i % len(COLOURS)]
        if band:
            upper = [px(x, b[1]) for x, b in zip(xs, band)]
            lower = [px(x, b[0]) for x, b in zip(xs, band)][::-1]
            d.polygon(upper + lower, fill=c + (50,))
        pts = [px(x, y) for x, y in zip(xs, ys)]
        if len(pts) > 1:
            d.line(pts, fill=c, width=2)
        for p in pts:
            d.ellipse([p[0] - 2, p[1] - 2, p[0] + 2, p[1] + 2], fill=c)
        d.text((W - RIGHT - 230, TOP + 6 + 14 * i), label, fill=c)
    img.save(path)
