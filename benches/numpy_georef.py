#!/usr/bin/env python3
"""The same georeferencing as `lidarmill georef`, written the way a user could with numpy,
pyproj (PROJ) and laspy, for the side-by-side benchmark in BENCHMARKS.md.

    python benches/numpy_georef.py --sensor S.json --trajectory T.sbet --out OUT.las [--compare LIDARMILL.las] SCAN.lmr

Streams the strip in chunks of 1 M pulses: trajectory interpolation (linear position, angles
unwrapped then linear), the lidar equation of FORMATS.md section 1 vectorised with numpy, ECEF ->
geodetic -> UTM with pyproj, LAS 1.4 point format 6 with laspy. With --compare it reads the
lidarmill LAS of the same strip and prints the largest coordinate difference.
"""
import argparse, json, math, time
import numpy as np
import laspy
from pyproj import Transformer

LMR_DTYPE = np.dtype([("time", "<f8"), ("range", "<f8"), ("scan", "<f4"), ("along", "<f4"),
                      ("intensity", "<u2"), ("ret", "u1"), ("nret", "u1"), ("flags", "<u4")])

def rx(a):
    c, s = np.cos(a), np.sin(a); o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)

def ry(a):
    c, s = np.cos(a), np.sin(a); o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)

def rz(a):
    c, s = np.cos(a), np.sin(a); o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)

def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sensor", required=True); ap.add_argument("--trajectory", required=True)
    ap.add_argument("--out", required=True); ap.add_argument("--compare"); ap.add_argument("scan")
    a = ap.parse_args()
    t_start = time.time()
    sensor = json.load(open(a.sensor))
    b = sensor["boresight_deg"]
    r_b_s = (rz(np.array(math.radians(b["heading"]))) @ ry(np.array(math.radians(b["pitch"])))
             @ rx(np.array(math.radians(b["roll"]))))
    lever = np.array(sensor["lever_arm_m"]); rho0 = sensor.get("range_offset_m", 0.0)
    sbet = np.fromfile(a.trajectory, dtype="<f8").reshape(-1, 17)
    ts, lat, lon, alt = sbet[:, 0], sbet[:, 1], sbet[:, 2], sbet[:, 3]
    roll, pitch = sbet[:, 7], sbet[:, 8]
    heading = np.unwrap(sbet[:, 9] - sbet[:, 10])
    raw = open(a.scan, "rb").read(12)
    hlen = int.from_bytes(raw[8:12], "little")
    header = json.loads(open(a.scan, "rb").read(12 + hlen)[12:])
    pulses = np.memmap(a.scan, dtype=LMR_DTYPE, mode="r", offset=12 + hlen)
    week = header["gps_week"]
    to_geod = Transformer.from_crs("EPSG:4978", "EPSG:4979")
    zone = int((math.degrees(lon.mean()) + 180) // 6) + 1
    epsg = (32600 if lat.mean() >= 0 else 32700) + zone
    to_utm = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    las_header = laspy.LasHeader(point_format=6, version="1.4")
    las_header.scales = [0.001, 0.001, 0.001]
    e0, n0 = to_utm.transform(math.degrees(lon[0]), math.degrees(lat[0]))
    las_header.offsets = [round(e0, -3), round(n0, -3), 0.0]
    las_header.add_crs(__import__("pyproj").CRS.from_epsg(epsg))
    a_e, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    n_points = 0
    with laspy.open(a.out, mode="w", header=las_header) as w:
        for s in range(0, len(pulses), 1_000_000):
            p = pulses[s:s + 1_000_000]
            p = p[(p["flags"] & 1) == 0]
            t = p["time"]
            inside = (t >= ts[0]) & (t <= ts[-1])
            p, t = p[inside], t[inside]
            la, lo, h = np.interp(t, ts, lat), np.interp(t, ts, lon), np.interp(t, ts, alt)
            r_n_b = rz(np.interp(t, ts, heading)) @ ry(np.interp(t, ts, pitch)) @ rx(np.interp(t, ts, roll))
            sl, cl, so, co = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
            north = np.stack([-sl * co, -sl * so, cl], -1)
            east = np.stack([-so, co, np.zeros_like(so)], -1)
            down = np.stack([-cl * co, -cl * so, -sl], -1)
            r_e_n = np.stack([north, east, down], -1)
            theta, psi = p["scan"].astype(float), p["along"].astype(float)
            u = np.stack([np.sin(psi), np.cos(psi) * np.sin(theta), np.cos(psi) * np.cos(theta)], -1)
            v_b = lever + (u @ r_b_s.T) * (p["range"] + rho0)[:, None]
            nn = a_e / np.sqrt(1 - e2 * sl * sl)
            pe = np.stack([(nn + h) * cl * co, (nn + h) * cl * so, (nn * (1 - e2) + h) * sl], -1)
            x = pe + np.einsum("nij,nj->ni", r_e_n @ r_n_b, v_b)
            glat, glon, gh = to_geod.transform(x[:, 0], x[:, 1], x[:, 2])
            east_m, north_m = to_utm.transform(glon, glat)
            rec = laspy.ScaleAwarePointRecord.zeros(len(p), header=las_header)
            rec.x, rec.y, rec.z = east_m, north_m, gh
            rec.gps_time = t + week * 604800.0 - 1e9
            rec.intensity = p["intensity"]
            rec.return_number, rec.number_of_returns = p["ret"], p["nret"]
            rec.point_source_id = np.full(len(p), int(header.get("strip", 1)) if str(header.get("strip", "1")).isdigit() else 1)
            w.write_points(rec)
            n_points += len(p)
    dt = time.time() - t_start
    print(f"{len(pulses)} pulses, {n_points} points in {dt:.2f} s ({len(pulses) / dt / 1e6:.2f} M pulses/s)")
    if a.compare:
        mine = laspy.read(a.out); theirs = laspy.read(a.compare)
        d = max(np.abs(mine.x - theirs.x).max(), np.abs(mine.y - theirs.y).max(), np.abs(mine.z - theirs.z).max())
        print(f"largest coordinate difference against {a.compare}: {d * 1000:.3f} mm over {len(mine.x)} points")

if __name__ == "__main__":
    main()
